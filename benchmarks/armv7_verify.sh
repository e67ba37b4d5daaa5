#!/usr/bin/env bash
# Verify murso-run, the static board program, on the Zynq-7000's Cortex-A9 (armv7) or the Zynq UltraScale+'s
# Cortex-A53 (aarch64) under qemu user-mode emulation, against the x86_64 build of the same program on the same
# ncnn bundle (the same int8 model).
#
# A documented manual / nightly check, not part of the test suite (tests/test_runner.py has a small armv7 case).
# Nothing is installed in a sysroot: murso-run is one static executable, so qemu runs it as is.
# Needs: cmake, patch, g++, g++-arm-linux-gnueabihf (or g++-aarch64-linux-gnu), libsodium-dev for each arch,
# nlohmann-json3-dev, qemu-user-static, binutils (readelf), file, /usr/bin/time (Debian package `time`).
#
# usage: benchmarks/armv7_verify.sh BUNDLE IMAGES LABELS [ARCH] [WORKDIR]
#   BUNDLE   an ncnn bundle (`murso-edge export --backend ncnn ...`)
#   IMAGES   folder of >= 64 images (e.g. a `murso-edge synth --ext png --split test` folder)
#   LABELS   their SPEED-format label JSON (the synth folder's test.json)
#   ARCH     armv7 (default; qemu-arm-static -cpu cortex-a9) or aarch64 (qemu-aarch64-static -cpu cortex-a53)
#   WORKDIR  where the CSVs and logs go (default /var/tmp/murso-edge-verify-ARCH)
# Prints the binary's ELF attributes and size, the pose agreement and the ESA of both runs, peak RSS and the
# per-image time UNDER EMULATION (qemu on this host: not a board figure); writes WORKDIR/verify.json.
set -euo pipefail

BUNDLE=$(realpath "$1")
IMAGES=$(realpath "$2")
LABELS=$(realpath "$3")
ARCH=${4:-armv7}
WORK=${5:-/var/tmp/murso-edge-verify-$ARCH}
HERE=$(cd "$(dirname "$0")/.." && pwd)
PY=${PY:-$HERE/.venv/bin/python}
[ -x "$PY" ] || PY=python3
export PYTHONPATH="$HERE/src${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$WORK"

case "$ARCH" in
  armv7) QEMU=qemu-arm-static; CPU=${QEMU_CPU:-cortex-a9} ;;
  aarch64) QEMU=qemu-aarch64-static; CPU=${QEMU_CPU:-cortex-a53} ;;
  *) echo "armv7_verify.sh: error: ARCH must be armv7 or aarch64, got '$ARCH'" >&2; exit 2 ;;
esac
for tool in "$QEMU" readelf file /usr/bin/time; do
  command -v "$tool" >/dev/null || { echo "armv7_verify.sh: error: $tool not found (apt install qemu-user-static binutils file time)" >&2; exit 2; }
done
N=$(find "$IMAGES" -maxdepth 1 -type f \( -iname '*.png' -o -iname '*.jpg' -o -iname '*.jpeg' -o -iname '*.bmp' \) | wc -l)
[ "$N" -ge 64 ] || { echo "armv7_verify.sh: error: $IMAGES has $N images, the check needs >= 64" >&2; exit 2; }

# Build (or find up to date) both programs: one command each, the README's.
for a in x86_64 "$ARCH"; do
  "$PY" -m murso_edge.cli.main build-runner --arch "$a"
done
X86=$HERE/build/runner-x86_64/murso-run
ARM=$HERE/build/runner-$ARCH/murso-run

echo "== $ARM"
file "$ARM"
readelf -A "$ARM" | grep -E "Tag_CPU_arch|Tag_FP_arch|Tag_Advanced_SIMD_arch|Tag_ABI_VFP_args" || true
if [ "$ARCH" = armv7 ] && readelf -A "$ARM" | grep -q VFPv4; then
  echo "armv7_verify.sh: error: $ARM uses VFPv4, which the Cortex-A9 does not have" >&2; exit 1
fi
file "$ARM" | grep -q "statically linked" || { echo "armv7_verify.sh: error: $ARM is not statically linked" >&2; exit 1; }
echo "binary size: $(stat -c %s "$ARM") bytes"

echo "== x86_64 (native) on $N images"
/usr/bin/time -v -o "$WORK/x86.time" "$X86" --bundle "$BUNDLE" --images "$IMAGES" --out "$WORK/x86.csv" \
  --timing "$WORK/x86-timing.csv" --threads 1
echo "== $ARCH under EMULATION ($QEMU -cpu $CPU) on $N images"
/usr/bin/time -v -o "$WORK/$ARCH.time" "$QEMU" -cpu "$CPU" "$ARM" --bundle "$BUNDLE" --images "$IMAGES" \
  --out "$WORK/$ARCH.csv" --timing "$WORK/$ARCH-timing.csv" --threads 1

"$PY" - "$WORK" "$ARCH" "$LABELS" "$ARM" "$CPU" <<'EOF'
import json, sys
from pathlib import Path

import numpy as np

from murso_edge.metrics.esa import esa_score
from murso_edge.metrics.submission import read_labels, read_submission
from murso_edge.pipeline.report import paired_se_rel

work, arch, labels, binary, cpu = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3]), Path(sys.argv[4]), sys.argv[5]
x86, arm, lab = read_submission(work / "x86.csv"), read_submission(work / f"{arch}.csv"), read_labels(labels)
names = sorted(x86)
assert sorted(arm) == names, "the two runs scored different images"
qa, ta = np.stack([arm[n][0] for n in names]), np.stack([arm[n][1] for n in names])
qx, tx = np.stack([x86[n][0] for n in names]), np.stack([x86[n][1] for n in names])
ql, tl = np.stack([lab[n][0] for n in names]), np.stack([lab[n][1] for n in names])
r_x86, r_arm = esa_score(ql, tl, qx, tx), esa_score(ql, tl, qa, ta)
esa_rel = (r_arm["esa"] - r_x86["esa"]) / r_x86["esa"]
se = paired_se_rel(r_arm["per_image"]["score"], r_x86["per_image"]["score"])
# the rotation angle between the two runs, per image: 4 asin(|qa - s qx| / 2) for unit quaternions (s the sign that
# makes them agree), which is 0 for equal poses (2 acos(|qa . qx|) is not: the CSV's 8 decimals leave |q| != 1)
ua, ux = qa / np.linalg.norm(qa, axis=1, keepdims=True), qx / np.linalg.norm(qx, axis=1, keepdims=True)
s = np.where((ua * ux).sum(1, keepdims=True) < 0, -1.0, 1.0)
angle = np.rad2deg(4 * np.arcsin(np.clip(np.linalg.norm(ua - s * ux, axis=1) / 2, 0.0, 1.0)))


def peak_rss_kb(path: Path) -> int:
    for line in path.read_text().splitlines():
        if "Maximum resident set size" in line:
            return int(line.split(":")[1])
    return -1


def median_ms(path: Path) -> float:
    rows = path.read_text().splitlines()[1:]
    return float(np.median([float(r.rsplit(",", 1)[1]) for r in rows]))


out = {
    "arch": arch,
    "emulated_cpu": cpu,
    "n_images": len(names),
    "max_abs_quaternion_diff": float(np.abs(qa * np.where((qa * qx).sum(1, keepdims=True) < 0, -1.0, 1.0) - qx).max()),
    "max_abs_position_diff_m": float(np.abs(ta - tx).max()),
    "angle_deg_median": float(np.median(angle)),
    "angle_deg_max": float(angle.max()),
    "esa_x86_64": r_x86["esa"],
    "esa_" + arch: r_arm["esa"],
    "esa_rel": esa_rel,
    "esa_rel_se": se,
    "binary_bytes": binary.stat().st_size,
    "peak_rss_kb_emulated": peak_rss_kb(work / f"{arch}.time"),
    "peak_rss_kb_x86_64": peak_rss_kb(work / "x86.time"),
    "median_ms_per_image_EMULATED": median_ms(work / f"{arch}-timing.csv"),
    "median_ms_per_image_x86_64_native": median_ms(work / "x86-timing.csv"),
}
(work / "verify.json").write_text(json.dumps(out, indent=2) + "\n")
print(f"| check ({arch} under qemu -cpu {cpu} vs x86_64, {len(names)} images) | value |")
print("| --- | --- |")
for k, v in out.items():
    print(f"| {k} | {v:.6g} |" if isinstance(v, float) else f"| {k} | {v} |")
ok = out["max_abs_quaternion_diff"] <= 1e-4 and out["max_abs_position_diff_m"] <= 1e-4 and abs(esa_rel) <= 1e-3
print("PASS" if ok else "FAIL", "(poses within 1e-4 in every component, ESA within 0.1 %)")
print("(peak RSS and time under emulation include qemu; the time is not a board figure)")
print("(int8: a float one ulp off next to a rounding boundary becomes the neighbouring int8 code in the next layer and")
print(" propagates; runner/patches make the armv7 kernels compute the x86 build's floats: docs/deploy.md section 3.5)")
sys.exit(0 if ok else 1)
EOF
