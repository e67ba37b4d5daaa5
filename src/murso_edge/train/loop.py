"""Float training of Mobile-URSONet: unattended, resumable, with periodic atomic checkpoints and a metrics log.

Images are a pure function of (seed, index) (synthetic) or of (seed, epoch, index) (SPEED), so the training stream
is fully described by the number of images already seen: resuming from ``last.pt`` restores weights, optimiser
state, the step counter and the torch RNG, and continues with the next image index, giving the same weights as an
uninterrupted run.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from murso_edge.data.augment import AugmentSpec, augment
from murso_edge.data.geometry import Camera
from murso_edge.data.mixture import MixedSceneDataset
from murso_edge.data.preprocess import to_input
from murso_edge.data.synthetic import SyntheticDataset
from murso_edge.distributed import join_process_group, ranks_weight_sha256
from murso_edge.errors import UserError
from murso_edge.evaluate import evaluate_predictor
from murso_edge.io import atomic_write
from murso_edge.model.checkpoint import (
    CheckpointMeta,
    Preprocessing,
    atomic_torch_save,
    checkpoint_dict,
    save_checkpoint,
)
from murso_edge.model.ursonet import MobileURSONet, encode_position
from murso_edge.train.engine import FitHooks, FitRun, FitState, Teacher, fit, make_optimizer, planned_images
from murso_edge.train.recipe import TrainRecipe


class TrainStream(Dataset):
    """Index i -> (input tensor, q, t) of the i-th training image, augmented with an RNG seeded by (seed, i).

    Over a scene mixture (:class:`MixedSceneDataset`) a sample is (input, q, t, scene index): the index lets a
    teacher distil only the images of its own scene, and ``scene_augment`` gives a scene its own augmentation
    (the images a v1-trained teacher scores should look like the images it was trained on).
    """

    def __init__(
        self,
        seed: int,
        length: int,
        augment_spec: AugmentSpec,
        pre: Preprocessing,
        base: Any,
        base_camera: Camera,
        scene_augment: dict[int, AugmentSpec] | None = None,
    ) -> None:
        self.seed, self.length, self.spec = seed, length, augment_spec
        self.pre, self.base, self.cam = pre, base, base_camera
        self.scene_augment = scene_augment or {}

    @classmethod
    def from_recipe(cls, recipe: TrainRecipe, pre: Preprocessing, base: Any, base_camera: Camera) -> TrainStream:
        names = list(recipe.data.scene_mix)  # scene k of the mixture is names[k - 1]; 0 is data.scene
        per_scene = {names.index(n) + 1: a for n, a in recipe.data.scene_augment.items()}
        return cls(recipe.seed, recipe.total_images, recipe.data.augment, pre, base, base_camera, per_scene)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        scene = self.base.scene_index(i) if isinstance(self.base, MixedSceneDataset) else None
        if isinstance(self.base, SyntheticDataset):
            s = self.base[i]
        else:  # a finite labelled dataset: a fresh seeded permutation each pass
            n = len(self.base)
            perm = np.random.default_rng([self.seed, i // n]).permutation(n)
            s = self.base[int(perm[i % n])]
        img, cam = s.image, self.cam
        if img.shape[:2] != (self.pre.input_height, self.pre.input_width):
            # shrink full frames first (intrinsics scaled with them): augmenting 1920x1200 would cost 100x more
            img = _shrink(img, self.pre.input_width, self.pre.input_height)
            cam = cam.resized(self.pre.input_width, self.pre.input_height)
        rng = np.random.default_rng([self.seed, i, 7])
        img, q, t = augment(img, s.q, s.t, cam, self.scene_augment.get(scene, self.spec), rng)  # type: ignore[arg-type]
        out = (
            torch.from_numpy(to_input(img, self.pre)),
            torch.from_numpy(np.asarray(q, np.float32)),
            torch.from_numpy(np.asarray(t, np.float32)),
        )
        return out if scene is None else (*out, torch.tensor(scene))


def _shrink(image: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def lr_at(recipe: TrainRecipe, images_seen: int) -> float:
    """Learning rate as a pure function of progress (no scheduler state to save)."""
    o = recipe.optim
    if o.warmup_images and images_seen < o.warmup_images:
        return o.lr * (images_seen + recipe.batch_size) / o.warmup_images
    frac = images_seen / recipe.total_images
    if o.schedule == "constant":
        return o.lr
    if o.schedule == "step":
        return o.lr * o.gamma ** sum(frac >= m for m in o.milestones)
    span = max(1, recipe.total_images - o.warmup_images)
    prog = min(1.0, (images_seen - o.warmup_images) / span)
    return o.lr * (o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * prog)))


def worker_init(_: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def build_data(recipe: TrainRecipe) -> tuple[Any, Camera, Any]:
    w, h = recipe.data.input_size
    if recipe.data.source == "synthetic":
        cam = Camera.speed().resized(w, h)
        d = recipe.data
        if d.scene_mix:
            from murso_edge.data.scenes import load_scene

            scenes = [d.scene] + [load_scene(name, "data.scene_mix").scene for name in d.scene_mix]
            weights = [1.0 - sum(d.scene_mix.values()), *d.scene_mix.values()]
            train = MixedSceneDataset(d.train_seed, recipe.total_images, cam, scenes, weights)
            val = MixedSceneDataset(d.val_seed, d.val_images, cam, scenes, weights)
            return train, cam, val
        train = SyntheticDataset(d.train_seed, recipe.total_images, cam, d.scene)
        val = SyntheticDataset(d.val_seed, d.val_images, cam, d.scene)
        return train, cam, val
    from murso_edge.data.speed import SpeedDataset, split_train_val

    full = SpeedDataset(recipe.data.root, "train")  # type: ignore[arg-type]
    train, val = split_train_val(full, recipe.seed)
    return train, full.camera, val


def _make_model(recipe: TrainRecipe) -> MobileURSONet:
    m = recipe.model
    if recipe.init is not None:
        from murso_edge.train.warm_start import warm_start

        try:
            return warm_start(recipe.init.from_model, recipe.init.orientation_head, m)
        except UserError as exc:
            raise UserError(f"recipe field 'init.from_model': {exc}") from None
    model = MobileURSONet(m.bins, m.width_mult, m.dropout, m.position_encoding)
    # Start the position head at the typical distance, so early steps learn direction, not scale.
    with torch.no_grad():
        model.pos[0].weight.mul_(0.01)
        prior = torch.tensor([[0.0, 0.0, recipe.data.scene.distance_median]])
        model.pos[0].bias.copy_(encode_position(prior, m.position_encoding)[0])
    return model


def load_train_state(src: Path) -> dict[str, Any]:
    """Read a resumable state (untrusted input): one-line errors for a missing, partial or foreign file."""
    if not src.is_file():
        raise UserError(f"{src}: no checkpoint to resume from")
    try:
        ck = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a partial file or a pickle payload is the user's input problem
        raise UserError(f"{src}: not a readable training checkpoint ({type(exc).__name__})") from None
    ts = ck.get("train_state") if isinstance(ck, dict) else None
    if not isinstance(ts, dict) or not all(k in ts for k in ("optimizer", "torch_rng", "images_seen", "log", "wall_s")):
        raise UserError(f"{src}: field 'train_state': missing or incomplete (not a resumable training checkpoint)")
    return ck


def train(
    recipe: TrainRecipe, resume: bool = False, max_images: int | None = None, resume_from: Path | None = None
) -> Path:
    """Train per ``recipe``; returns the path of the final checkpoint (``model.pt`` in ``out_dir``).

    ``max_images`` stops early (after that many images in total) with a resumable ``last.pt``, for tests and
    for chopping a long run into pieces.
    """
    rank, size = _init_distributed(recipe)
    out = Path(recipe.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    threads = recipe.threads or os.cpu_count() or 1
    torch.set_num_threads(threads)
    torch.manual_seed(recipe.seed)
    device = "cuda" if recipe.device in ("auto", "cuda") and torch.cuda.is_available() else "cpu"
    if recipe.device == "cuda" and device != "cuda":
        raise UserError("recipe field 'device': cuda was asked for but no CUDA device is available")

    w, h = recipe.data.input_size
    pre = Preprocessing(input_width=w, input_height=h)
    train_base, cam, val_data = build_data(recipe)
    model = _make_model(recipe).to(device)
    mem = torch.channels_last if recipe.channels_last else torch.contiguous_format
    model = model.to(memory_format=mem)
    o = recipe.optim
    opt = make_optimizer(model, o.name, o.lr, o.weight_decay, o.momentum)

    state = FitState()
    last = out / "last.pt"
    if resume or resume_from is not None:
        src = Path(resume_from) if resume_from is not None else last
        ck = load_train_state(src)
        try:
            model.load_state_dict(ck["state_dict"])
            opt.load_state_dict(ck["train_state"]["optimizer"])
        except (RuntimeError, ValueError, KeyError, TypeError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UserError(f"{src}: does not fit this recipe's model: {first}") from None
        torch.set_rng_state(ck["train_state"]["torch_rng"])
        state = FitState(**{k: ck["train_state"][k] for k in ("images_seen", "log", "wall_s")})

    meta = CheckpointMeta(model=model.config, preprocessing=pre, training={})

    def checkpoint(st: FitState) -> None:
        meta.training = _training_meta(recipe, st)
        ck = checkpoint_dict(model, meta)
        ck["train_state"] = {"optimizer": opt.state_dict(), "torch_rng": torch.get_rng_state(), **st.as_dict()}
        atomic_torch_save(ck, last)

    def validate(st: FitState, losses: dict[str, float], lr: float) -> dict[str, Any]:
        return _validate(model, val_data, pre, device, recipe, st, losses, lr)

    hooks = FitHooks(
        validate=validate,
        validate_every=recipe.val_every_images,
        checkpoint=checkpoint,
        checkpoint_every=recipe.checkpoint_every_images,
        on_log=lambda log: _write_log(out, log),
    )
    run = FitRun(
        head=model.config,
        total_images=recipe.total_images,
        batch_size=recipe.batch_size,
        beta=recipe.beta,
        grad_clip=o.grad_clip,
        seed=recipe.seed,
        workers=recipe.data.workers,
        worker_init=worker_init,
        device=device,
        memory_format=mem,
    )
    stream = TrainStream.from_recipe(recipe, pre, train_base, cam)
    teacher = _teacher(recipe, device, mem)
    state = fit(
        model,
        stream,
        opt,
        lambda seen: lr_at(recipe, seen),
        run,
        state=state,
        stop_at=max_images,
        hooks=hooks,
        teacher=teacher,
    )
    if size > 1:
        meta.training = {**_training_meta(recipe, state), "distributed": ranks_weight_sha256(model)}
        if rank != 0:
            return last
    if state.images_seen >= planned_images(recipe.total_images, recipe.batch_size * size):
        meta.training = {
            **_training_meta(recipe, state),
            **({"distributed": meta.training["distributed"]} if size > 1 else {}),
        }
        save_checkpoint(model.to(memory_format=torch.contiguous_format).cpu(), meta, out / "model.pt")
        return out / "model.pt"
    return last


def _teacher(recipe: TrainRecipe, device: str, mem: torch.memory_format) -> Teacher | None:
    """The recipe's scene teacher (``distill``), read as untrusted input: its bins must be the student's."""
    d = recipe.distill
    if d is None:
        return None
    from murso_edge.model.checkpoint import load_checkpoint

    try:
        model, meta = load_checkpoint(d.from_model, expect_bins=recipe.model.bins)
    except UserError as exc:
        raise UserError(f"recipe field 'distill.from_model': {exc}") from None
    model = model.to(device).to(memory_format=mem).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    group = list(recipe.data.scene_mix).index(d.scene) + 1  # scene 0 of the mixture is data.scene
    return Teacher(model, meta.model, d.settings, group=group)


def _init_distributed(recipe: TrainRecipe) -> tuple[int, int]:
    """Join the process group torchrun describes (WORLD_SIZE > 1): gloo on CPU, nccl on CUDA."""
    return join_process_group(cuda=recipe.device in ("auto", "cuda") and torch.cuda.is_available())


def _validate(model, val_data, pre, device, recipe, state: FitState, losses: dict[str, float], lr) -> dict[str, Any]:
    from murso_edge.evaluate import torch_predictor

    model.eval()
    res, _ = evaluate_predictor(torch_predictor(model, device), val_data, pre, batch_size=64)
    return {
        "images_seen": state.images_seen,
        "epoch": state.images_seen / recipe.epoch_images,
        "wall_s": state.wall_s,
        "lr": lr,
        "train_loss_ori": losses["ori"],
        "train_loss_pos": losses["pos"],
        "val_esa": res["esa"],
        "val_e_q_deg": res["e_q_deg"],
        "val_e_q_deg_median": res["e_q_deg_median"],
        "val_e_t_rel": res["e_t_rel"],
        "val_e_t_m": res["e_t_m"],
    }


def _write_log(out: Path, log: list[dict[str, Any]]) -> None:
    if not log:
        return
    with atomic_write(out / "log.csv", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(log[0].keys()))
        wr.writeheader()
        wr.writerows(log)
    with atomic_write(out / "log.json") as f:
        json.dump(log, f, indent=1)


def _training_meta(recipe: TrainRecipe, state: FitState) -> dict[str, Any]:
    return {
        "recipe": recipe.model_dump(mode="json"),
        "images_seen": state.images_seen,
        "epochs": state.images_seen / recipe.epoch_images,
        "wall_s": state.wall_s,
        "device": "cuda" if torch.cuda.is_available() and recipe.device != "cpu" else "cpu",
        "threads": torch.get_num_threads(),
        "torch": str(torch.__version__),
        "data": f"{recipe.data.source} input {recipe.data.input_size[0]}x{recipe.data.input_size[1]}",
    }
