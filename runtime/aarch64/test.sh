#!/usr/bin/env bash
# Cross-builds the runtime's tests for aarch64 and runs them under qemu-user: the kernel tests
# (kernels::, NEON against the portable path) and the golden-fixture tests (backbone against
# MinkowskiEngine, heads against EconomicGrasp) on each CPU given: `-cpu max` (NEON with
# dotprod and i8mm: the `smmla` int8 kernel), `-cpu cortex-a76` (dotprod, no i8mm: `sdot`),
# `-cpu cortex-a53` (neither: the widening int8 kernel); then `runtime detect` on the demo
# scene on 1 and 2 threads, whose grasps must be the same bytes. Speed cannot be measured under
# emulation (qemu runs the NEON code some 50× slower than a core would, unevenly by instruction).
#
#   runtime/aarch64/test.sh [CPU...]        # default: max cortex-a76 cortex-a53
#
# Installs what is missing (the rustup target; gcc-aarch64-linux-gnu, libc6-dev-arm64-cross and
# qemu-user through apt-get, as root or with sudo). The x86 build is untouched: the linker and
# runner are set in the environment here, and the aarch64 build lives in its own target
# directory (CARGO_TARGET_DIR, default target/cross) so it never waits on the x86 one.
# Environment: ECONGRASP_SHARED (fixtures; default ../shared beside the repository),
# TESTS (test filter of the lib tests, default `kernels::`), GOLDEN (filter of the integration
# tests, default `golden`; empty: none), DETECT=0 (no detect runs), NICE (prefix of the heavy
# commands, e.g. `nice -n 19`).
set -euo pipefail

root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
target=aarch64-unknown-linux-gnu
sysroot=/usr/aarch64-linux-gnu
cpus=("$@")
[ ${#cpus[@]} -gt 0 ] || cpus=(max cortex-a76 cortex-a53)
nice=${NICE:-}
shared=$(cd "${ECONGRASP_SHARED:-$root/../shared}" 2>/dev/null && pwd || echo "${ECONGRASP_SHARED:-$root/../shared}")
export ECONGRASP_SHARED=$shared
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$root/target/cross}

# --- tools ---------------------------------------------------------------------------------
if ! rustup target list --installed | grep -qx "$target"; then
    rustup target add "$target"
fi
pkgs=()
command -v aarch64-linux-gnu-gcc >/dev/null || pkgs+=(gcc-aarch64-linux-gnu)
[ -e "$sysroot/lib/libc.so.6" ] || pkgs+=(libc6-dev-arm64-cross)
command -v qemu-aarch64 >/dev/null || pkgs+=(qemu-user)
if [ ${#pkgs[@]} -gt 0 ]; then
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo=sudo
    $sudo apt-get update
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y --no-install-recommends "${pkgs[@]}"
fi
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
# `cargo test --target aarch64-unknown-linux-gnu` runs through qemu too, with this runner.
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L $sysroot -cpu ${cpus[0]}"

# --- build -----------------------------------------------------------------------------------
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
t0=$(date +%s)
$nice cargo test --no-run --target "$target" -p econgrasp-runtime 2>&1 | tee "$out/build.log"
echo "build: $(($(date +%s) - t0)) s"
# Copies of the test binaries and of `runtime`, so that a build during the (long) runs changes
# nothing under test.
exe() { sed -n "s|^ *Executable $1 (\(.*\))\$|\1|p" "$out/build.log"; }
cp "$(exe unittests\ src/lib.rs)" "$out/lib-tests"
cp "$(exe tests/integration.rs)" "$out/integration-tests"
cp "$CARGO_TARGET_DIR/$target/debug/runtime" "$out/runtime"

# --- run -------------------------------------------------------------------------------------
tests=${TESTS:-kernels::}
golden=${GOLDEN-golden}
detect=${DETECT:-1}
status=0
for cpu in "${cpus[@]}"; do
    qemu=(qemu-aarch64 -L "$sysroot" -cpu "$cpu")
    echo "=== qemu-aarch64 -cpu $cpu ==="
    # Test binaries run in the package directory, as under `cargo test`.
    run() {
        local what=$1 t
        shift
        t=$(date +%s)
        if (cd runtime && $nice "${qemu[@]}" "$@") 2>&1 | tee "$out/log"; then
            echo "--- $cpu $what: ok ($(($(date +%s) - t)) s)"
        else
            echo "--- $cpu $what: FAILED ($(($(date +%s) - t)) s)"
            status=1
        fi
        grep -E "^test result:" "$out/log" | sed "s/^/--- $cpu $what: /" || true
    }
    (cd runtime && "${qemu[@]}" "$out/lib-tests" kernels::tests::kernels_path_names_and_override_parse \
        --nocapture 2>&1) | grep "active kernel path" | sed "s/^/--- $cpu: /" || true
    run "kernel tests ($tests)" "$out/lib-tests" -q "$tests"
    # forward_time only times the backbone (meaningless under emulation, and slow).
    [ -z "$golden" ] || run "golden tests ($golden)" "$out/integration-tests" -q "$golden" --skip forward_time

    # detect on 1 and 2 threads: the same grasp bytes.
    [ "$detect" = 1 ] || continue
    for model in models/edge.int8.safetensors models/edge.f32.safetensors; do
        for th in 1 2; do
            ECONGRASP_THREADS=$th $nice "${qemu[@]}" "$out/runtime" detect --model "$model" \
                --input models/demo/demo_scene.ply --nms --top 10 \
                --out "$out/grasps-$th.npy" >"$out/detect-$th.txt" 2>&1 || {
                cat "$out/detect-$th.txt"
                status=1
            }
        done
        if cmp -s "$out/grasps-1.npy" "$out/grasps-2.npy"; then
            echo "--- $cpu detect $(basename "$model"): 1 and 2 threads give the same grasp bytes" \
                "($(sha256sum <"$out/grasps-1.npy" | cut -c1-16))"
        else
            echo "--- $cpu detect $(basename "$model"): 1 and 2 threads DIFFER"
            status=1
        fi
        head -n 1 "$out/detect-1.txt" | sed "s/^/--- $cpu detect $(basename "$model"): /"
    done
done
exit $status
