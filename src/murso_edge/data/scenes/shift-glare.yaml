# Held-out optics: over-exposed frames with strong bloom and lens flare on every image.
description: bloom, lens flare and over-exposure on every image (glare shift)
base: v1
seed: 102
sun_intensity: [1.2, 2.0]
exposure_ev: [0.8, 2.0]
bloom_probability: 1.0
bloom_strength: [0.6, 1.5]
bloom_threshold: [0.4, 0.7]
bloom_sigma: [0.02, 0.06]
flare_probability: 1.0
flare_strength: [0.3, 0.8]
