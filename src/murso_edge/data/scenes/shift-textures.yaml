# Held-out surfaces and materials: a darker body (albedo 0.2-0.4 against broad's 0.4-0.9) with fine, deep relief
# (panel seams and bolts or crinkled foil, 3-8 cm tiles at 4-6x broad's strongest bump), glossy GGX microfacet
# shading (broad trains on Blinn-Phong only) with a strong specular lobe, edges taped dark or bright, and a bright
# solar panel with cells (0.5-0.8 against broad's 0.06-0.2: the body/panel contrast inverted).
# The first version (panels, GGX, body 0.15-0.45) moved the 8-bin model's ESA by 3 % (0.289 vs 0.281 on v1, 200
# images); this one by about 2x (docs/robustness.md). A still darker body (0.05-0.2) or deeper relief (6-10) moved
# it no further (100 images each), so the shift is the surfaces', not the target vanishing into the black sky.
description: darker glossy body with fine deep relief (panels or foil), GGX shading, dark or bright edge tape, bright panel (surface and material shift)
base: v1
seed: 104
ggx_probability: 1.0
roughness: [0.02, 0.1]
body_albedo: [0.2, 0.4]
face_albedo_factor: [0.4, 1.6]
body_specular: [2.0, 4.0]
body_textures: {panels: 0.5, mli: 0.5}
texture_scale_m: [0.03, 0.08]
texture_strength: [4.0, 6.0]
edge_gain: [-0.8, 1.5]
edge_width_m: [0.01, 0.03]
panel_cells_probability: 1.0
panel_cell_count: [3, 8]
panel_albedo: [0.5, 0.8]
