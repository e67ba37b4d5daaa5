# The four synthetic shift sets of issue 25, each held out from training in one way (docs/robustness.md):
# lighting, optics, background, surfaces. Each renders with its preset's own seed (101-104: never a training,
# validation, calibration or test seed) and the reference poses (3-20 m). A recipe names this file:
#   eval: {shift: eval-sets/shift-synthetic.yaml}                       # n as below
#   eval: {shift: [{include: eval-sets/shift-synthetic.yaml, n: 200}]}  # every set's n replaced
description: synthetic shift sets (dark, glare, textured Earth, surfaces), 500 images each
sets:
  - {name: shift-dark, scene: shift-dark, n: 500}
  - {name: shift-glare, scene: shift-glare, n: 500}
  - {name: shift-earth, scene: shift-earth, n: 500}
  - {name: shift-textures, scene: shift-textures, n: 500}
