# Held-out lighting: under-exposed frames lit edge-on or from behind (no front-lit mirroring), little ambient.
description: under-exposed, grazing and back-lit Sun (lighting shift)
base: v1
seed: 101
front_lit_probability: 0.0
sun_grazing_probability: 0.6
sun_grazing_deg: 12.0
sun_intensity: [0.6, 1.0]
ambient_max: 0.03
exposure_ev: [-2.0, -1.0]
full_well: [800.0, 4000.0]
read_noise: [0.005, 0.02]
