# Held-out surfaces: panelled body with seams and bolts, GGX microfacet shading (broad trains on Blinn-Phong), a
# darker body than panel (the contrast of v1 inverted), glossy (low roughness), bright edge tape, solar cells.
description: panelled body with bolts and edge tape, glossy GGX microfacet shading, body darker than panel (surface shift)
base: v1
seed: 104
ggx_probability: 1.0
roughness: [0.05, 0.25]
body_albedo: [0.15, 0.45]
face_albedo_factor: [0.6, 1.4]
body_specular: [0.8, 2.0]
body_textures: {panels: 1.0}
texture_scale_m: [0.12, 0.3]
texture_strength: [0.5, 1.5]
edge_gain: [0.5, 1.2]
edge_width_m: [0.01, 0.03]
panel_cells_probability: 1.0
panel_cell_count: [3, 8]
panel_albedo: [0.25, 0.45]
