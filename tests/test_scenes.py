"""Scene presets and the broad renderer: v1 bit for bit, each appearance field doing what it says, labels untouched.

The v1 hashes below were computed with main's renderer (commit 8d88900) before any of this code existed:
    cd /tmp && PYTHONPATH=/work/main/src python -c "... hashlib.sha256(render_sample(seed, i, cam, spec)[0].tobytes())"
They pin what every existing recipe, test split, calibration set and checkpoint's training scene means.
"""

import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from murso_edge.cli.main import app
from murso_edge.data import background, sensor, surfaces
from murso_edge.data.geometry import Camera
from murso_edge.data.scenes import load_scene, preset_names
from murso_edge.data.synthetic import SPLIT_SEEDS, SceneSpec, SyntheticDataset, _grazing, render, render_sample
from murso_edge.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = dict(distance_min=3.0, distance_max=20.0, distance_median=8.0, distance_log_sigma=0.35)
V1_HASHES = [  # (scene, width, height, seed, index, sha256 of the uint8 image)
    ("default", 96, 60, 0, 0, "7992ce0bcca449de9b22794e9f3144ed54491671bb6e7595f36ac6a294bff8ce"),
    ("default", 96, 60, 3, 7, "c0ff36c41fee18d93ae2e20acedab38ece0f8d97a176a2643c21d9b7959175a8"),
    ("default", 192, 120, 1, 123, "a8b9467c6fa1b029f88189dda38df6e51e34c244a3fbdc05f2f632b7ddb7ca56"),
    ("default", 192, 120, 2, 4, "ba01366e7f5cde4ab0f835e3eb851c937d13bda854d040d8caab02ab4cddf179"),
    ("reference", 96, 60, 0, 0, "5cf4b9e4fbb068c0d01909d983ffc0d28b092b2cc8a70c5711e0c36334147f39"),
    ("reference", 96, 60, 2, 4, "53855c5718c0cbe3f4c5e7ad3e150f07de029f1cf005d50441edee14ee257cd0"),
    ("reference", 192, 120, 0, 0, "22e61b9e99c43212df10b26ba9d7b686eda32a9aed1faf2277dd5bb5583e4401"),
    ("reference", 192, 120, 3, 7, "b02713881489a7256fcbbe0684c1e61d9cd3c14ce9a5adce0b29f518aaa06c36"),
]
# sha256 over the first 24 images (192x120) of the test (3) and calib (2) splits of the reference models' scene
V1_SPLIT_HASHES = {
    3: "2d6f1ea13ef48927d3b4451489a430a48d9869cd1e19c4a645289f058af74517",
    2: "df5aeb9dc90905f2600821a27c2d6f81d62321f8d484d7ada5d941e87f1edb43",
}
V1_FIELDS = {  # the fields SceneSpec had before issue 25
    *REFERENCE,
    "center_sigma",
    "earth_probability",
    "front_lit_probability",
    "ambient_max",
    "blur_sigma_max",
    "noise_sigma_max",
    "supersample",
}
# a clean base for measuring one field at a time: no Earth, no blur, no noise (v1 otherwise)
CLEAN = SceneSpec(**REFERENCE, earth_probability=0.0, blur_sigma_max=0.0, noise_sigma_max=0.0)
CAM = Camera.speed().resized(192, 120)


def _imgs(spec: SceneSpec, n: int = 6, seed: int = 5, cam: Camera = CAM):
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        from murso_edge.data.synthetic import sample_pose

        q, t = sample_pose(rng, spec, cam)
        out.append(render(q, t, cam, rng, spec))
    return out


def _with(**kw) -> SceneSpec:
    return CLEAN.model_copy(update=kw)


def _away(mask: np.ndarray, px: int = 3) -> np.ndarray:
    """Pixels more than ``px`` // 2 from the object (anti-aliased edges carry some of the object's light)."""
    return ~cv2.dilate(mask.astype(np.uint8), np.ones((px, px), np.uint8)).astype(bool)


@pytest.mark.parametrize("scene,w,h,seed,i,digest", V1_HASHES)
def test_v1_images_are_bit_identical_to_main(scene, w, h, seed, i, digest):
    spec = SceneSpec() if scene == "default" else load_scene("v1").scene
    img, _, _ = render_sample(seed, i, Camera.speed().resized(w, h), spec)
    assert hashlib.sha256(img.tobytes()).hexdigest() == digest


@pytest.mark.parametrize("seed", sorted(V1_SPLIT_HASHES))
def test_v1_splits_are_bit_identical_to_main(seed):
    ds = SyntheticDataset(seed, 24, CAM, SceneSpec(**REFERENCE))
    h = hashlib.sha256()
    for i in range(24):
        h.update(ds[i].image.tobytes())
    assert h.hexdigest() == V1_SPLIT_HASHES[seed]


def test_checkpoint_scenes_resolve_to_v1():
    """The scene recorded in the shipped checkpoints (and the old default) is the v1 preset, field for field."""
    from murso_edge.data.sources import scene_of
    from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing

    for name in ("reference-8bins", "reference-16bins"):
        card = json.loads((ROOT / "models" / f"{name}.card.json").read_text())
        recorded = {k: card["training"]["scene"][k] for k in REFERENCE if k in card["training"]["scene"]}
        assert recorded == REFERENCE, name
    meta = CheckpointMeta(preprocessing=Preprocessing(), training={"recipe": {"data": {"scene": dict(REFERENCE)}}})
    assert scene_of(meta) == load_scene("v1").scene
    assert load_scene("v1").scene == SceneSpec(**REFERENCE)


def test_presets_load_and_shift_sets_have_their_own_seeds():
    names = preset_names()
    assert {"v1", "broad", "shift-dark", "shift-glare", "shift-earth", "shift-textures"} <= set(names)
    seeds = [load_scene(n).seed for n in names if n.startswith("shift-")]
    assert None not in seeds and len(set(seeds)) == len(seeds)
    assert not set(seeds) & set(SPLIT_SEEDS.values()) and 20 not in seeds  # not a split, not broad's train stream
    broad = load_scene("broad").scene
    assert len({broad, load_scene("broad").scene, SceneSpec()}) == 2  # hashable (frozen), by value
    for n in names:
        p = load_scene(n)
        assert p.description and (n == "v1" or p.scene != load_scene("v1").scene)
        if n.startswith("shift-"):
            assert p.scene != broad


def test_docs_table_lists_every_scene_field():
    text = (ROOT / "docs" / "data.md").read_text()
    missing = [f for f in SceneSpec.model_fields if f"`{f}`" not in text]
    assert not missing


def test_labels_do_not_depend_on_appearance():
    """Image i's pose is the same under every preset sharing the pose fields (pose is drawn first)."""
    v1 = load_scene("v1").scene
    for i in range(12):
        _, q0, t0 = render_sample(7, i, CAM, v1)
        for n in preset_names():
            _, q, t = render_sample(7, i, CAM, load_scene(n).scene)
            assert np.array_equal(q, q0) and np.array_equal(t, t0), (n, i)


def test_broad_is_deterministic_in_any_order_and_independent_of_caches():
    broad = load_scene("broad").scene
    a = [render_sample(4, i, CAM, broad)[0] for i in (0, 1, 2, 3, 4, 5)]
    surfaces.texture_tile.cache_clear()
    background._earth_albedo_cached.cache_clear()
    from murso_edge.data import noise

    noise.pooled_noise.cache_clear()
    b = [render_sample(4, i, CAM, broad)[0] for i in (5, 3, 1, 4, 2, 0)]
    for i, img in zip((5, 3, 1, 4, 2, 0), b):
        assert np.array_equal(a[i], img)
    assert not np.array_equal(a[0], a[1])


def test_exposure_scales_linear_radiance():
    base, up, down = _imgs(CLEAN), _imgs(_with(exposure_ev=(1.0, 1.0))), _imgs(_with(exposure_ev=(-1.0, -1.0)))
    for (b, m), (u, _), (d, _) in zip(base, up, down):
        sel = m & (b > 10) & (b < 120)
        assert sel.sum() > 20
        assert np.abs(u[sel].astype(float) - 2 * b[sel]).max() <= 1.5  # 2^1 on unsaturated pixels
        assert np.abs(d[sel].astype(float) - b[sel] / 2).max() <= 1.0
    assert (
        np.mean([u.mean() for u, _ in up]) > np.mean([b.mean() for b, _ in base]) > np.mean([d.mean() for d, _ in down])
    )


def test_gamma_encodes_as_a_power_law():
    base, g = _imgs(CLEAN), _imgs(_with(gamma=(2.2, 2.2)))
    for (b, m), (x, _) in zip(base, g):
        sel = m & (b >= 20)
        expect = 255.0 * (b[sel] / 255.0) ** (1 / 2.2)
        assert np.abs(x[sel] - expect).max() <= 4.0  # the base itself is rounded to 8 bits
        assert x[sel].mean() > b[sel].mean()


def test_shot_noise_variance_follows_the_signal():
    """Residual variance against the noiseless image is s / N (s: signal in full-scale units, N: full well)."""
    n_e = 200.0
    base, noisy = _imgs(CLEAN, 8), _imgs(_with(full_well=(n_e, n_e)), 8)
    s = np.concatenate([b[m] for b, m in base]).astype(float) / 255
    r = np.concatenate([x[m] for (x, m) in noisy]).astype(float) / 255 - s
    for lo, hi in ((0.15, 0.3), (0.3, 0.6)):
        sel = (s > lo) & (s < hi)
        assert sel.sum() > 200
        assert abs(r[sel].var() / (s[sel].mean() / n_e) - 1.0) < 0.25


def test_read_noise_std():
    base, noisy = _imgs(CLEAN), _imgs(_with(read_noise=(0.02, 0.02)))
    r = np.concatenate(
        [x[m & (b > 30) & (b < 220)] - b[m & (b > 30) & (b < 220)].astype(float) for (b, m), (x, _) in zip(base, noisy)]
    )
    assert abs(r.std() / (0.02 * 255) - 1.0) < 0.15


def test_hot_pixels_are_isolated_saturated_points():
    frac = 0.002
    base, hot = _imgs(CLEAN, 4), _imgs(_with(hot_pixel_fraction=(frac, frac)), 4)
    count = 0
    for (b, m), (x, _) in zip(base, hot):
        sky = ~cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert b[sky].max() == 0
        spots = sky & (x >= 204)
        count += spots.sum()
        neighbours = cv2.dilate(np.where(spots, 0, x).astype(np.uint8), np.ones((3, 3), np.uint8))
        assert (neighbours[spots] < 60).mean() > 0.9  # isolated: their surroundings stay dark
    expected = frac * 192 * 120 * 4 * 0.9  # ~90 % of the frame is sky here
    assert 0.6 * expected < count < 1.4 * expected


def test_stars_are_bright_points_on_black_sky_and_never_on_earth():
    base = _imgs(CLEAN, 4)
    starry = _imgs(_with(stars_probability=1.0, stars_count=(150, 150), stars_brightness=(1.0, 1.0)), 4)
    for (b, m), (x, _) in zip(base, starry):
        sky = ~cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert b[sky].max() == 0
        peaks = sky & (x > 40) & (x == cv2.dilate(x, np.ones((3, 3), np.uint8)))
        assert peaks.sum() >= 30
        assert (x[sky] == 0).mean() > 0.9  # points, not a glow
    # a black Earth (surface: the whole frame, or the part below a horizon) hides the stars behind it
    stars_only = _with(stars_probability=1.0, stars_count=(300, 300))
    behind_earth = stars_only.model_copy(
        update=dict(earth_probability=1.0, earth_generators={"surface": 1.0}, earth_brightness=(0.0, 0.0))
    )
    open_sky = sum((x[~m] > 40).sum() for x, m in _imgs(stars_only, 8))
    with_earth = sum((x[~m] > 40).sum() for x, m in _imgs(behind_earth, 8))
    assert with_earth < 0.7 * open_sky


def test_jpeg_is_the_last_step_at_the_drawn_quality():
    base, jp = _imgs(CLEAN, 3), _imgs(_with(jpeg_probability=1.0, jpeg_quality=(20, 20)), 3)
    for (b, _), (x, _) in zip(base, jp):
        ok, buf = cv2.imencode(".jpg", b, [cv2.IMWRITE_JPEG_QUALITY, 20])
        assert np.array_equal(x, cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE))
        assert not np.array_equal(x, b)
    # lower quality, larger error against the lossless image
    fine = _imgs(_with(jpeg_probability=1.0, jpeg_quality=(95, 95)), 3)
    err = lambda imgs: np.mean([np.abs(x.astype(float) - b).mean() for (b, _), (x, _) in zip(base, imgs)])  # noqa: E731
    assert err(jp) > 2 * err(fine) > 0


def test_sun_intensity_and_earth_light_brighten_the_target_only():
    base = _imgs(CLEAN)
    bright = _imgs(_with(sun_intensity=(2.0, 2.0)))
    earthlit = _imgs(_with(earth_light=(1.0, 1.0)))
    for (b, m), (x, _), (e, _) in zip(base, bright, earthlit):
        # brighter target; nothing lights up on the black sky (no Earth here; rods can be thinner than the mask)
        sky = (b == 0) & _away(m, 5)
        assert x[m].mean() > b[m].mean() and x[sky].max() <= 1
        assert e[m].mean() >= b[m].mean() and e[sky].max() <= 1
    assert sum(e[m].mean() > b[m].mean() + 0.5 for (b, m), (e, _) in zip(base, earthlit)) >= 3


def test_grazing_sun_is_edge_on_to_the_view():
    rng = np.random.default_rng(0)
    for _ in range(50):
        sun, view = rng.normal(size=3), rng.normal(size=3)
        sun, view = sun / np.linalg.norm(sun), view / np.linalg.norm(view)
        g = _grazing(sun, view, rng, 10.0)
        assert abs(np.linalg.norm(g) - 1) < 1e-9
        assert abs(np.degrees(np.arcsin(g @ view))) <= 10.0 + 1e-9


def test_bloom_and_flare_add_light_around_and_away_from_the_target():
    base = _imgs(CLEAN)
    bloomed = _imgs(_with(bloom_probability=1.0, bloom_strength=(1.0, 1.0), bloom_threshold=(0.3, 0.3)))
    flared = _imgs(_with(flare_probability=1.0, flare_strength=(0.6, 0.6)))
    ring_gain, far_gain = [], []
    for (b, m), (x, _), (f, _) in zip(base, bloomed, flared):
        ring = cv2.dilate(m.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool) & ~m
        ring_gain.append(x[ring].mean() - b[ring].mean())
        assert (x.astype(int) >= b).all()
        far = _away(m, 15)
        assert b[far].max() == 0
        far_gain.append(f[far].astype(float).sum())  # ghosts and streak land away from the target
    assert np.mean(ring_gain) > 2.0
    assert sum(g > 100 for g in far_gain) >= len(far_gain) - 2


@pytest.mark.parametrize("field", ["defocus", "motion_blur"])
def test_blur_fields_soften_edges_and_keep_energy(field):
    kw = {
        "defocus": dict(defocus_probability=1.0, defocus_radius=(0.02, 0.02)),
        "motion_blur": dict(motion_blur_probability=1.0, motion_blur_length=(0.05, 0.05)),
    }[field]
    for (b, _), (x, _) in zip(_imgs(CLEAN, 4), _imgs(_with(**kw), 4)):
        grad = lambda a: (np.diff(a.astype(float), axis=0) ** 2).sum() + (np.diff(a.astype(float), axis=1) ** 2).sum()  # noqa: E731
        assert grad(x) < 0.7 * grad(b)
        assert abs(x.astype(float).sum() / b.astype(float).sum() - 1) < 0.05


def test_textures_add_structure_inside_faces():
    def inner_detail(spec):
        vals = []
        for x, m in _imgs(spec, 6):
            inner = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            lap = np.abs(cv2.Laplacian(x.astype(np.float32), cv2.CV_32F))
            vals.append(lap[inner].mean() if inner.any() else 0.0)
        return np.mean(vals)

    flat = inner_detail(CLEAN)
    assert inner_detail(_with(body_textures={"mli": 1.0}, texture_scale_m=(0.2, 0.2))) > flat + 1.0
    assert inner_detail(_with(body_textures={"panels": 1.0})) > flat + 0.5


def test_ggx_distribution_is_normalised_and_scalar_matches_vector():
    """D(h) (n.h) integrates to 1 over the hemisphere (the microfacet normalisation); scalar == vector shading."""
    theta = np.linspace(0, np.pi / 2, 20001)
    for r in (0.2, 0.5, 0.9):
        integrand = surfaces.ggx_distribution(np.cos(theta), r) * np.cos(theta) * np.sin(theta) * 2 * np.pi
        assert abs(np.trapezoid(integrand, theta) - 1.0) < 2e-3
    rng = np.random.default_rng(1)
    for model in ("blinn_phong", "ggx"):
        mat = surfaces.Material(0.6, 0.4, 20.0, 0.4, model)
        for _ in range(20):
            n, v, l1, l2 = (x / np.linalg.norm(x) for x in rng.normal(size=(4, 3)))
            lights = [(l1, 1.3), (l2, 0.2)]
            vec = surfaces.reflect(n[None, :].astype(np.float32), v, lights, mat, mat.albedo, 0.05)[0]
            assert abs(vec - surfaces.reflect_one(n, v, lights, mat, 0.05)) < 1e-4


def test_shading_model_and_materials_change_the_target_not_the_background():
    base = _imgs(CLEAN)
    for kw in (dict(ggx_probability=1.0), dict(body_specular=(0.9, 0.9)), dict(panel_cells_probability=1.0)):
        other = _imgs(_with(**kw))
        assert any(not np.array_equal(x[m], b[m]) for (b, m), (x, _) in zip(base, other)), kw
        assert all(np.array_equal(x[_away(m)], b[_away(m)]) for (b, m), (x, _) in zip(base, other)), kw


def test_earth_generators_cover_the_frame_and_follow_the_sun():
    rng = np.random.default_rng(3)
    for _ in range(30):
        sun = rng.normal(size=3)
        sun /= np.linalg.norm(sun)
        img, cover, d = background.planet(rng, 60, 96, sun, 1.0)
        assert cover.mean() > 0.0 and abs(np.linalg.norm(d) - 1) < 1e-9  # never misses the frame
        assert img.min() >= 0
    # lit from the camera's side (the Sun behind the camera) the disc is bright; from behind the Earth it is dark
    lit = [background.planet(np.random.default_rng(i), 60, 96, np.array([0, 0, -1.0]), 1.0) for i in range(10)]
    dark = [background.planet(np.random.default_rng(i), 60, 96, np.array([0, 0, 1.0]), 1.0) for i in range(10)]
    assert np.mean([i.sum() for i, _, _ in lit]) > 5 * np.mean([i.sum() for i, _, _ in dark]) + 1
    for i in range(10):
        img, cover, _ = background.surface(np.random.default_rng(i), 60, 96, np.array([0, 0, -1.0]), 1.0)
        assert cover.mean() > 0.05 and img.max() > 0


def test_every_appearance_field_changes_some_image():
    """Each field broad sets, put back to its v1 default in an all-features-on broad scene, changes some image."""
    broad = load_scene("broad").scene
    on = {f: 1.0 for f in SceneSpec.model_fields if f.endswith("_probability") and f != "earth_probability"}
    on.update(ggx_probability=0.5, front_lit_probability=broad.front_lit_probability)
    full = broad.model_copy(update=on)
    defaults = SceneSpec()
    base = [render_sample(9, i, CAM, full)[0] for i in range(8)]
    checked = 0
    for f in SceneSpec.model_fields:
        if f in V1_FIELDS or getattr(full, f) == getattr(defaults, f):
            continue
        spec = full.model_copy(update={f: getattr(defaults, f)})
        imgs = [render_sample(9, i, CAM, spec)[0] for i in range(8)]
        assert any(not np.array_equal(a, b) for a, b in zip(base, imgs)), f
        checked += 1
    assert checked >= 35


def test_sensor_gamma_lut_matches_power():
    x = np.linspace(0, 1, 1001, dtype=np.float32)
    assert np.abs(sensor.encode_gamma(x, 2.2) - x ** (1 / 2.2)).max() < 2e-3


# --- bad input: one line naming the file and field, exit 2, nothing written


def _cli(*args):
    return CliRunner().invoke(app, list(args))


@pytest.mark.parametrize(
    "text,expect",
    [
        ("exposure_evv: [0, 1]\n", r"bad\.yaml: field 'exposure_evv': unknown key"),
        ("exposure_ev: high\n", r"bad\.yaml: field 'exposure_ev': .*tuple"),
        ("gamma: [2.0, 1.0]\n", r"bad\.yaml: field 'gamma': .*low > high"),
        ("seed: x\n", r"bad\.yaml: field 'seed': .*integer"),
        ("base: nope\n", r"bad\.yaml: field 'base': 'nope': unknown scene preset"),
        ("earth_generators: {moon: 1.0}\n", r"bad\.yaml: field 'earth_generators\.moon.*'planet'"),
    ],
)
def test_bad_preset_file_is_one_line_and_writes_nothing(tmp_path, text, expect):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    for cmd in (["samples", "--out", str(tmp_path / "s.png")], ["synth", "--out", str(tmp_path / "syn"), "--n", "2"]):
        r = _cli(*cmd, "--scene", str(bad))
        assert r.exit_code == 2, r.output
        assert re.search(expect, r.output) and len(r.output.strip().splitlines()) == 1, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.yaml"]


def test_unknown_preset_name_is_one_line(tmp_path):
    r = _cli("samples", "--scene", "shift-darkk", "--out", str(tmp_path / "s.png"))
    assert r.exit_code == 2 and "unknown scene preset" in r.output and "shift-dark" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not list(tmp_path.iterdir())
    with pytest.raises(UserError, match="unknown scene preset"):
        load_scene("nope")


def test_recipe_scene_by_name_and_its_errors(tmp_path):
    from murso_edge.config import load_config
    from murso_edge.train.recipe import TrainRecipe

    good = tmp_path / "r.yaml"
    good.write_text("data:\n  scene: {preset: broad, distance_max: 15.0}\n")
    r = load_config(TrainRecipe, good)
    assert r.data.scene.distance_max == 15.0 and r.data.scene.exposure_ev == load_scene("broad").scene.exposure_ev
    # what a checkpoint records (the dumped fields) reads back to the same scene
    assert SceneSpec.model_validate(r.data.scene.model_dump(mode="json")) == r.data.scene
    bad = tmp_path / "b.yaml"
    bad.write_text("data:\n  scene: shift-darkk\n")
    with pytest.raises(UserError, match=r"b\.yaml: field 'data\.scene': .*unknown scene preset"):
        load_config(TrainRecipe, bad)
    assert load_config(TrainRecipe, ROOT / "recipes" / "train-broad-8bins.yaml").data.scene == load_scene("broad").scene


def test_samples_and_evaluate_take_a_preset(tmp_path, tiny_checkpoint):
    out = tmp_path / "s.png"
    r = _cli("samples", "--scene", "shift-glare", "--rows", "1", "--cols", "2", "--size", "96x60", "--out", str(out))
    assert r.exit_code == 0, r.output
    grid = cv2.imread(str(out))
    assert grid.shape == (60, 192, 3)
    js = tmp_path / "e.json"
    r = _cli("evaluate", "--model", str(tiny_checkpoint), "--scene", "shift-dark", "--n", "4", "--json", str(js))
    assert r.exit_code == 0, r.output
    doc = json.loads(js.read_text())
    assert doc["scene"] == "shift-dark" and doc["seed"] == load_scene("shift-dark").seed and doc["n_images"] == 4
    r = _cli("evaluate", "--model", str(tiny_checkpoint), "--data", str(tmp_path), "--scene", "v1")
    assert r.exit_code == 2 and "only with --data synthetic" in r.output
