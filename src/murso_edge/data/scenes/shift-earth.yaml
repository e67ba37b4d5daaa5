# Held-out backgrounds: a textured planet or close Earth surface behind the target in every image (the worst case
# seen with another renderer), lit by the same Sun, with Earth-albedo light on the target.
description: textured Earth (planet limb or close surface) behind every image, partial Earth (background shift)
base: v1
seed: 103
earth_probability: 1.0
earth_generators: {planet: 0.6, surface: 0.4}
earth_brightness: [0.8, 1.6]
earth_light: [0.1, 0.4]
