#!/usr/bin/env bash
# Verify a murso-edge deploy bundle on aarch64 (the Zynq UltraScale+ A53 ISA) under qemu user-mode emulation.
#
# A documented manual / nightly check, not part of the test suite (it downloads ~150 MB and runs emulated).
# Needs root (apt-get) on a Debian host. Nothing runs natively as arm64 on the host: debootstrap's first stage
# only unpacks Debian's arm64 packages, the remaining .debs (python3) are unpacked with dpkg-deb, and pip
# installs PyPI's aarch64 wheels of onnxruntime, numpy and opencv into a folder for the target platform.
# The bundle's run.py then runs under qemu-aarch64-static with that folder as its sysroot.
#
# usage: benchmarks/aarch64_verify.sh BUNDLE IMAGES X86_CSV [WORKDIR]
#   BUNDLE   folder written by `murso-edge export`
#   IMAGES   folder of images (e.g. a `murso-edge synth --ext png` test split)
#   X86_CSV  the same images' submission CSV from an x86 run of BUNDLE/run.py
#   WORKDIR  where the arm64 userland and wheels go (default /var/tmp/murso-edge-arm64; this script owns it)
# Writes WORKDIR/aarch64.csv, WORKDIR/aarch64-timing.csv, WORKDIR/compare.json and prints the comparison.
set -euo pipefail

BUNDLE=$(realpath "$1")
IMAGES=$(realpath "$2")
X86_CSV=$(realpath "$3")
WORK=${4:-/var/tmp/murso-edge-arm64}
ROOT=$WORK/rootfs
SITE=$WORK/site-aarch64
HERE=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$WORK"

if ! command -v qemu-aarch64-static >/dev/null || ! command -v debootstrap >/dev/null; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq qemu-user-static debootstrap
fi

# The host's own Debian mirror and release, as apt is configured here.
MIRROR=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/*.sources 2>/dev/null || true)
[ -n "$MIRROR" ] || MIRROR=$(awk '/^deb / {print $2; exit}' /etc/apt/sources.list)
SUITE=$(. /etc/os-release && echo "$VERSION_CODENAME")

if [ ! -e "$ROOT/usr/bin/python3" ]; then
  if [ ! -d "$ROOT/var/cache/apt/archives" ]; then
    debootstrap --foreign --arch=arm64 --variant=minbase --include=python3 "$SUITE" "$ROOT" "$MIRROR"
  fi
  for deb in "$ROOT"/var/cache/apt/archives/*.deb; do
    dpkg-deb -x "$deb" "$ROOT"
  done
fi
# qemu-user 7.2 passes the host's x86 /proc/cpuinfo through to the guest; onnxruntime's bundled cpuinfo library
# then dereferences a NULL table while the extension loads (SIGSEGV at import). qemu -L looks paths up in the
# sysroot first, so an arm64 cpuinfo there (here: 4x Cortex-A53, part 0xd03, as on a Zynq UltraScale+) fixes it.
mkdir -p "$ROOT/proc"
: > "$ROOT/proc/cpuinfo"
for i in 0 1 2 3; do
  printf 'processor\t: %s\nBogoMIPS\t: 100.00\nFeatures\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 cpuid\n' "$i" \
    >> "$ROOT/proc/cpuinfo"
  printf 'CPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x0\nCPU part\t: 0xd03\nCPU revision\t: 4\n\n' \
    >> "$ROOT/proc/cpuinfo"
done
PYVER=$(basename "$(ls "$ROOT"/usr/bin/python3.[0-9]* | grep -E 'python3\.[0-9]+$' | head -1)" | sed 's/python//')
echo "arm64 userland: Debian $SUITE, python $PYVER"

if [ ! -d "$SITE/onnxruntime" ]; then
  python3 -m pip install -q --target "$SITE" --only-binary=:all: --python-version "$PYVER" --implementation cp \
    --platform manylinux_2_28_aarch64 --platform manylinux_2_27_aarch64 --platform manylinux_2_17_aarch64 \
    --platform manylinux2014_aarch64 onnxruntime numpy opencv-python-headless
fi

# Emulate the board's core, not qemu's default "max" CPU: a Cortex-A53 is ARMv8.0 without the dot-product and
# i8mm extensions, so onnxruntime picks the int8 kernels a Zynq UltraScale+ really runs. QEMU_CPU overrides.
QEMU_CPU=${QEMU_CPU:-cortex-a53}
run_arm() {
  PYTHONPATH="$SITE" PYTHONHOME="$ROOT/usr" qemu-aarch64-static -cpu "$QEMU_CPU" -L "$ROOT" \
    "$ROOT/usr/bin/python$PYVER" "$@"
}
run_arm -c "import platform, numpy, onnxruntime, cv2; print('emulated $QEMU_CPU', platform.machine(), 'numpy', numpy.__version__, 'onnxruntime', onnxruntime.__version__, 'opencv', cv2.__version__)"
run_arm "$BUNDLE/run.py" --bundle "$BUNDLE" --images "$IMAGES" --out "$WORK/aarch64.csv" \
  --timing "$WORK/aarch64-timing.csv" --threads 1

"$HERE/.venv/bin/murso-edge" score --submission "$WORK/aarch64.csv" --reference "$X86_CSV" --json "$WORK/compare.json"
echo "per-image time under EMULATION (qemu-user on $(uname -m); not a board figure):"
awk -F, 'NR > 1 {print $2}' "$WORK/aarch64-timing.csv" | sort -n | awk '{a[NR] = $1} END {print "  median " a[int((NR + 1) / 2)] " ms over " NR " images"}'
