# The broad training scene of issue 25: the reference poses, with materials, textures, Earths, stars, lighting,
# optics and sensor randomised around what a real camera on a servicer would see. Shift presets hold out the
# extremes of several of these axes (see docs/data.md).
description: broad training scene (textured materials, three Earth generators, stars, optics and sensor noise)
base: v1
front_lit_probability: 0.6
sun_grazing_probability: 0.15
sun_grazing_deg: 15.0
sun_intensity: [0.6, 1.4]
earth_light: [0.0, 0.25]
ambient_max: 0.06
body_albedo: [0.4, 0.9]
face_albedo_factor: [0.8, 1.2]
body_specular: [0.1, 0.6]
face_specular_factor: [0.7, 1.3]
body_shininess: [6.0, 60.0]
panel_albedo: [0.06, 0.2]
panel_specular: [0.2, 0.8]
body_textures: {plain: 0.3, mli: 0.7}
texture_scale_m: [0.1, 0.4]
texture_strength: [0.3, 1.2]
edge_gain: [-0.2, 0.3]
panel_cells_probability: 0.5
earth_probability: 0.55
earth_generators: {v1: 0.4, planet: 0.4, surface: 0.2}
earth_brightness: [0.6, 1.3]
stars_probability: 0.2
stars_count: [10, 150]
stars_brightness: [0.2, 0.8]
bloom_probability: 0.2
bloom_strength: [0.1, 0.5]
flare_probability: 0.1
flare_strength: [0.05, 0.3]
defocus_probability: 0.15
defocus_radius: [0.002, 0.008]
motion_blur_probability: 0.15
motion_blur_length: [0.004, 0.02]
exposure_ev: [-1.0, 0.7]
full_well: [1500.0, 30000.0]
read_noise: [0.0, 0.015]
hot_pixel_fraction: [0.0, 0.0002]
gamma: [0.8, 1.4]
jpeg_probability: 0.4
jpeg_quality: [60, 95]
