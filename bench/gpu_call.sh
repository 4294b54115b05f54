#!/usr/bin/env bash
# One device call's worth of GPU measurements, by stage; each stage leaves its numbers under $OUT.
# Run on the GPU box from the project root with `.gl/` (Vulkan loader debs) and `.gpubuild/` files carried:
# `qpa-gpu.tar.xz` (the packaged extension from crates/qpa-py/package.sh), `site.tar.xz` (the MuJoCo/MJX
# wheels unpacked), `pylib.tar.xz` (dm_control for Python 3.12) and, when there is room, `kernels-*.tar.xz`
# (the caches a previous call brought back): `bash bench/gpu_call.sh prepare build` makes all but the last.
# Carry for every stage: [".gl", ".gpubuild/qpa-gpu.tar.xz", ".gpubuild/site.tar.xz", ".gpubuild/pylib.tar.xz",
# ".gpubuild/kernels-cubecl.tar.xz"] (49 MiB with the repo, plus what of the kernel caches fits).
#   bash bench/gpu_call.sh compare|cublas|bench|micro|cache|reward|scan|matvec|sac|profile|autotune|iteration|env|precision|train|mlp|probe [extra args]
# Stages (the networks on QPA_DEVICE, default cuda; vulkan is the portable path):
#   compare  the SAC rows on cuda and vulkan beside PyTorch's in one call (QPA_REWARD=1: the reward rows too;
#          QPA_MATMULS="pieces cublas": the cuda rows once per QPA_MATMUL way, default cublas), then latest.csv
#   cublas the networks' matmuls through cuBLAS (QPA_MATMUL=cublas): products and gradients against float64 at
#          the networks' shapes, the SAC update against the CPU backend, then the SAC rows with cuBLAS and
#          with the default way (pieces), one process each
#   bench  every row of the GPU issue's table that needs no physics, in one call: PyTorch SAC baselines
#          (batched fp32/TF32/bf16 and one process per run), then `qpa bench` at f32 (with the device vs
#          CPU check at f32) and f16: SAC rows R = 1, 5, 15, 45, the op floor, --micro parts, reward-model
#          step and 500k relabel.
#   micro  one process: SAC rows at R = 15 and the parts of an update (--micro) in f16 and f32, the device
#          vs CPU drift at f16, cubecl's compile and autotune logs sampled every 2 s (compile-time timeline).
#   cache  (a build with the kernel-cache feature) the f16 SAC row at R = 15 twice in fresh processes, the
#          second starting from the first's kernel cache (cubecl's and the driver's pipeline cache).
#   reward the reward-model and relabel rows (f32) alone beside their PyTorch baseline (bench/torch_reward.py),
#          with QPA_CHECK_CPU=N the device-vs-CPU check (f32, N updates), then long f16 SAC rows at QPA_RUNS
#          (default 15; e.g. 240,480 for the largest R) (~9 min)
#   scan   the reward model's predictions, device vs CPU, at several row counts (`--predict-scan`)
#   matvec batched matmuls and gradients vs float64 on the host (`--matmul-scan`), burn's and in pieces
#   sac    the SAC rows alone at QPA_RUNS / QPA_PRECISION (one fresh process: ~4 min); `sac --kernels` also
#          lists the kernels of one update at the largest R (launches, device time each, the device's idle time)
#   profile  every kernel of one SAC update from CUPTI (cuBLAS and graph-replayed ones too): launches and device
#          time per kernel, graph and eager (bench/profile_update.py); QPA_PROFILE_ITERATION=1 also one step of
#          the iteration stage's training, and how much of the step's wall-clock the device is busy
#   autotune  the f16 SAC row at R = 15 under cubecl's autotune levels (QPA_AUTOTUNE_LEVELS, default
#          "minimal balanced"), a fresh process and kernel cache each (~8 min)
#   iteration  `qpa bench --iteration` on walker_walk QPA, 15 runs on MJX: the
#          whole-iteration row and the projected wall-clock of the 500k-step sweep (one training: ~7 min).
#   env    jax_env.bench for the tasks not yet measured on a GPU, B = 64, 1024,
#          8192 beside raw mjx.step and dm_control, and the cpu backend on all cores to QPA_CPU_MAX_BATCH
#          (default 1024) and serial to B = 64 (B = 15 too);
#          extra args replace the task list. Each task compiles 30-110 s per batch size: all compile side
#          by side first (into JAX's persistent cache), then one process measures.
#   precision  MJX env rows and the walker's divergences at TF32 (JAX's default
#          on the H100) and at `highest` (jax_env's setting), side by side in one call (~7 min).
#   train  a short walker_walk QPA sweep (3 budgets x 5 seeds = 15 runs in one batch) on MJX + Vulkan, or
#          QPA_TRAIN_CONFIGS' groups, for QPA_TRAIN_S seconds; a sweep left in /tmp/sweep (QPA_SWEEP_DIR) by an
#          earlier call on the warm box resumes; QPA_TRAIN_RESUME_S resumes it once more within the call;
#          QPA_CHECK_CPU=N runs the device-vs-CPU check beside it, QPA_SAC_S the SAC rows at QPA_RUNS after it;
#          QPA_RESUME_DEVICE resumes on another device (cross-device resume: QPA_DEVICE=vulkan QPA_RESUME_DEVICE=cuda).
# On the dev machine first: `bash bench/gpu_call.sh prepare build` makes every carried folder.
set -uo pipefail
stage=${1:?stage: compare, cublas, bench, micro, cache, reward, scan, matvec, sac, autotune, iteration, env, precision, train, or on the dev machine prepare or pack-site}
shift
if [ "$stage" = prepare ]; then
  # (dev machine, once per fresh machine: it keeps nothing) every ignored folder the stages carry:
  # .gl (Vulkan loaders) and the MuJoCo/MJX wheels from ../shared/device/prepare.sh, the wheels unpacked
  # into .gpubuild/site.tar.xz, dm_control and its compiled needs for the box's Python 3.12 in .pylib/
  # (without the locomotion/dog assets and tests no task here reads: 25 MB instead of 65), and with
  # `prepare build` the Vulkan extension .gpubuild/qpa-gpu.tar.xz (~16 min cold on 2 cores).
  set -e
  bash ../shared/device/prepare.sh
  grep -qx '/.pylib/' .git/info/exclude || echo '/.pylib/' >> .git/info/exclude
  grep -qx '/.gpubuild/' .git/info/exclude || echo '/.gpubuild/' >> .git/info/exclude
  # (with trimesh: mujoco-mjx 3.17 imports it when it loads a model, and a sweep on MJX fails without it)
  rm -rf .gpubuild/whl && mkdir -p .gpubuild/whl && cp .whl/mujoco*.whl .whl/trimesh*.whl .gpubuild/whl/
  bash bench/gpu_call.sh pack-site
  pins=$(grep -E '^dm_control==' jax_env/requirements.txt)
  rm -rf /tmp/qpa-pylib && mkdir -p /tmp/qpa-pylib
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d /tmp/qpa-pylib "$pins" dm-env dm-tree labmaze lxml protobuf pyparsing tqdm
  rm -rf .pylib && mkdir .pylib
  for w in /tmp/qpa-pylib/*.whl; do unzip -q -o "$w" -d .pylib; done
  (cd .pylib/dm_control && rm -rf locomotion/soccer locomotion/walkers suite/dog_assets mujoco/testing blender \
    mjcf/test_assets third_party suite/all_domains.png)
  find .pylib -name '*_test.py' -delete
  # carried as one xz archive: 10 MB instead of the folder's 25, room in the 64 MiB carry for the kernel caches
  XZ_OPT=-9 tar -C .pylib -cJf .gpubuild/pylib.tar.xz .
  if [ "${1:-}" = build ]; then
    PYO3_PYTHON=python3 bash crates/qpa-py/package.sh && cp dist/qpa-gpu.tar.xz .gpubuild/
  fi
  du -sh .gl .gpubuild/site.tar.xz .gpubuild/pylib.tar.xz .gpubuild/qpa-gpu.tar.xz 2>/dev/null || true
  exit 0
fi
if [ "$stage" = pack-site ]; then
  # (dev machine) the wheels in .gpubuild/whl unpacked as `pip install --target` would lay them out (these
  # wheels have no .data folders and no entry points), as one xz archive
  rm -rf .gpubuild/site && mkdir -p .gpubuild/site
  for w in .gpubuild/whl/*.whl; do unzip -q -o "$w" -d .gpubuild/site; done
  tar -C .gpubuild/site -cJf .gpubuild/site.tar.xz . && rm -rf .gpubuild/site
  ls -la .gpubuild/site.tar.xz
  exit 0
fi
OUT=${OUT:?OUT must name the output folder}
for f in .gl/*.deb; do dpkg -x "$f" /; done
ldconfig
export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
mkdir -p /tmp/q && tar -C /tmp/q -xf .gpubuild/qpa-gpu.tar.*
# The MuJoCo/MJX wheels: as wheels in whl/, or unpacked and xz-compressed by `bash bench/gpu_call.sh pack-site`
# on the dev machine (site.tar.xz: 19.6 MB instead of the wheels' 32.6, room in the carry for a kernel cache)
if [ -f .gpubuild/site.tar.xz ]; then
  mkdir -p /tmp/site && tar -C /tmp/site -xJf .gpubuild/site.tar.xz
elif ls .gpubuild/whl/*.whl > /dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .gpubuild/whl/*.whl
fi
# dm_control and its needs: .gpubuild/pylib.tar.xz (from `prepare`), or the .pylib folder itself
pylib=$PWD/.pylib
if [ -f .gpubuild/pylib.tar.xz ]; then
  pylib=/tmp/pylib && mkdir -p $pylib && tar -C $pylib -xJf .gpubuild/pylib.tar.xz
fi
export PYTHONPATH=/tmp/q/qpa-gpu:/tmp/site:$pylib PYTHONUNBUFFERED=1 QPA_PYTHON_PATH=/tmp/q/qpa-gpu
export XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
export CUBECL_AUTOTUNE_LEVEL=${CUBECL_AUTOTUNE_LEVEL:-minimal}
# The networks' device for every stage (QPA_DEVICE: cuda, the fast path on NVIDIA, or vulkan, the portable one)
dev=${QPA_DEVICE:-cuda}
# A kernel cache an earlier call brought back (cubecl's under /tmp/qpa-kernels, the driver's pipelines
# under ~/.cache/nvidia) starts this call's processes warm; the cache stage clears it for its cold pass.
# JAX's persistent compilation cache (jax_env/compile_cache.py) the same way: the MJX programs of each task and
# batch size (30-110 s of compile each on this box) travel in the same archive.
export QPA_KERNEL_CACHE=/tmp/qpa-kernels QPA_JAX_CACHE=/tmp/qpa-jax
# Only where the cache is not there yet: on a warm box (a later call of the same lease) the cache grew from the
# carried one during the earlier calls, and unpacking the archive over it would put the older kernels back
# (bench/results/2026-12-22-h100-check-passes-and-walker-sweep.md: each of three calls on one H100 started again
# from the carried cache, 23-24 MB back to 17 MB, and recompiled what the call before had compiled).
for k in .gpubuild/kernels*.tar.xz; do
  [ -f "$k" ] || continue
  top=$(tar -tJf "$k" 2>/dev/null | head -n 1)
  top=${top%/}
  if [ -n "$top" ] && [ -d "/$top" ] && [ -n "$(ls -A "/$top" 2>/dev/null)" ]; then
    echo "kernel cache /$top is already here (a warm box): $k not unpacked over it" >&2
  else
    tar -C / -xJf "$k"
  fi
done
# every stage leaves the caches as they are at its end in $OUT, one archive each (a returned file may have at
# most 16 MiB; a single archive of all three was 19-26 MB on an H200 and did not come back): kernels-cubecl
# (burn's compiled kernels and autotune results), kernels-nvidia (the driver's pipeline cache), kernels-jax
# (JAX's persistent compilation cache: the MJX programs). Carry as .gpubuild/kernels-*.tar.xz what fits the
# 64 MiB beside the four files above (49 MiB).
keep_caches() {
  local name dir
  for name in cubecl:tmp/qpa-kernels nvidia:${HOME#/}/.cache/nvidia jax:tmp/qpa-jax; do
    dir=${name#*:}
    [ -d "/$dir" ] && XZ_OPT="${XZ_OPT:--T0 -9}" tar -C / -cJf "$OUT/kernels-${name%%:*}.tar.xz" "$dir" 2>/dev/null
  done
  du -sh /tmp/qpa-kernels /tmp/qpa-jax "$HOME/.cache/nvidia" "$OUT"/kernels-*.tar.xz > "$OUT/cache_sizes.txt" 2>&1
}
# A call brings back at most 8 files from $OUT (the rest are left out by count): every stage's numbers and logs
# go into one archive, results.tar.gz, beside the kernel cache (a second stage in the same call packs into
# results-2.tar.gz, and so on: each archive keeps its own stage's files). While the stage runs the archive is
# results[-N].tar, which `pack_so_far` appends each finished process's files to: a call cut by its limit before
# the stage's end still brings back one file with everything finished so far, not loose files past the count.
stage_tar=$OUT/results.tar
k=1
while [ -e "$stage_tar" ] || [ -e "$stage_tar.gz" ]; do k=$((k + 1)); stage_tar=$OUT/results-$k.tar; done
# pack_so_far PATTERN...: $OUT's files matching the patterns (a process that has finished) into the archive now
pack_so_far() {
  local p f
  for p in "$@"; do for f in "$OUT"/$p; do
    [ -f "$f" ] && tar -C "$OUT" -rf "$stage_tar" --remove-files "${f#"$OUT"/}"
  done; done
}
pack_results() {
  keep_caches
  (cd "$OUT" && ls -la . > listing.txt && find . -maxdepth 1 -type f ! -name 'kernels-*.tar.xz' ! -name 'results*.tar.gz' \
    ! -name 'results*.tar' -printf '%P\n' | tar -rf "$stage_tar" -T - --remove-files)
  gzip -f "$stage_tar"
  ls -la "$OUT"
}
trap pack_results EXIT
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$OUT/gpu.txt"
stamp() { while IFS= read -r l; do echo "$(date +%s) $l"; done; }
# start_check LIMIT_S: the device at f32 against the CPU backend from the same start (`--check-cpu
# $QPA_CHECK_CPU`: N SAC updates at R = 3, 256x2, then the reward model), in the background for at most
# LIMIT_S seconds, its pid in $check; its numbers do not depend on what else the box runs meanwhile
start_check() {
  timeout "$1" python -m qpa bench --device "$dev" --runs 1 --iters 3 --precision f32 --no-sac --matmul 256 \
    --check-cpu "$QPA_CHECK_CPU" --out "$OUT/check_cpu.md" 2>&1 | stamp > "$OUT/check_cpu.log" &
  check=$!
}
# sac_f16_rows LIMIT_S ITERS: the f16 SAC rows at QPA_RUNS (default 15), each timed over ITERS calls, for at
# most LIMIT_S seconds; each row saves itself with its device memory before the next, larger one
sac_f16_rows() {
  timeout "$1" python -m qpa bench --device "$dev" --runs "${QPA_RUNS:-15}" --iters "$2" --precision f16 --no-reward \
    --matmul 1024 --row-cap-s 15 --out "$OUT/sac_f16.md" 2>&1 | stamp > "$OUT/sac_f16.log"
}
# start_compiles LIMIT_S PRECISION TASK... -- BATCH...: each task and batch compiles its MJX programs in its
# own background process into JAX's persistent cache (PRECISION: JAX_DEFAULT_MATMUL_PRECISION, empty for
# jax_env's own); gather_compiles waits for all of them and puts their compile times and exit statuses in
# $OUT/compile.log (a compile cut by the limit leaves the measuring process to compile that one cold)
start_compiles() {
  local limit=$1 prec=$2 t b; shift 2
  local ts=(); while [ "$1" != -- ]; do ts+=("$1"); shift; done; shift
  for t in "${ts[@]}"; do for b in "$@"; do
    ( env ${prec:+JAX_DEFAULT_MATMUL_PRECISION=$prec} timeout "$limit" python -m jax_env.bench --compile-only --tasks "$t" --batches "$b" 2>&1
      echo "compile ${prec:+$prec }$t B=$b: exit $?" ) | grep --line-buffered -v '^Failed to import' > "$OUT/compile_${prec}_${t}_$b.log" &
  done; done
}
gather_compiles() { wait; cat "$OUT"/compile_*.log > "$OUT/compile.log" && rm -f "$OUT"/compile_*.log; }
# cubecl_logs: cubecl's compile and autotune logs into $OUT/compile.log and $OUT/autotune.log, through a
# cubecl.toml in the project root. qpa leaves cubecl's configuration to such a file when there is one, so
# the file names the kernel cache and the autotune level too: without them the processes of the call
# compiled and tuned from nothing, and brought nothing back (H200, 2026-12-24). Removed at the end of the call.
cubecl_logs() {
  cat > cubecl.toml <<EOF
[environment]
path = { directory = "$QPA_KERNEL_CACHE" }
[compilation]
cache = true
logger = { level = "basic", file = "$OUT/compile.log" }
[autotune]
level = "${CUBECL_AUTOTUNE_LEVEL:-minimal}"
logger = { level = "minimal", file = "$OUT/autotune.log" }
EOF
}
# warm_kernels LIMIT_S DEVICE [TAG]: one process per precision of QPA_PRECISION and row of QPA_RUNS, side by
# side, each meeting its SAC row once, for at most LIMIT_S seconds: the first update's NVRTC compiles and
# autotune trials (338 trials, 483 s, for 34 matmul keys of one process on an H200, 2026-12-24) run on
# several cores at once and land in the shared kernel cache (its database takes several writers), so the
# timed process after them starts warm. Each process's first-call seconds are in
# $OUT/warm_TAG_PRECISION_R.md (TAG: the device, or what the caller names), measured with the others beside
# it; warm.txt has their exit statuses.
warm_kernels() {
  local p r pids=() tag=${3:-$2}
  for p in ${QPA_PRECISION:-f32 bf16 f16}; do for r in $(echo "${QPA_RUNS:-1,5,15,45}" | tr , ' '); do
    ( s=$(date +%s)
      timeout "$1" python -m qpa bench --device "$2" --runs "$r" --iters 1 --precision "$p" --no-reward \
        --matmul 256 --row-cap-s 1 --out "$OUT/warm_${tag}_${p}_$r.md" > "$OUT/warm_${tag}_${p}_$r.log" 2>&1
      echo "warm $tag $p R=$r: exit $? after $(( $(date +%s) - s )) s" >> "$OUT/warm.txt" ) &
    pids+=($!)
  done; done
  wait "${pids[@]}"
}

# cuda_install: what the CUDA backend loads (the driver, NVRTC, cuBLAS and cuBLASLt, the headers) as the box has
# them, into $OUT/cuda_install.txt
cuda_install() {
  { ls -la /usr/local/cuda/include/crt/mma.h /usr/local/cuda/include/cuda_fp16.h 2>&1
    python - <<'PY' 2>&1
import glob, sys
for p in sys.path:
    for f in glob.glob(p + "/nvidia/*/lib/libnvrtc*") + glob.glob(p + "/nvidia/*/lib/libcublas*"):
        print(f)
PY
    ldconfig -p | grep -E 'libcuda.so|libnvrtc|libcublas' ; nvcc --version | tail -2; } > "$OUT/cuda_install.txt" 2>&1
}

case "$stage" in
compare)
  # the GPU issue's rows side by side in one call on one card, each process in turn (never two at once): the
  # PyTorch SAC baselines (batched fp32, TF32, bf16), then `qpa bench` on each of QPA_DEVICES (default
  # "cuda vulkan") at each of QPA_PRECISION (default "f32 bf16 f16") and QPA_RUNS (default 1,5,15,45),
  # QPA_COMPARE_S seconds a device (default 150); with QPA_REWARD=1 the reward-model and relabel rows too
  # beside bench/torch_reward.py; then bench/latest.py writes latest.csv from all of it. QPA_WARM_S=N first
  # fills the kernel cache from one process per precision side by side (warm_kernels, at most N s a device);
  # QPA_COMPILE_LOG=1 keeps cubecl's compile and autotune logs. QPA_MATMULS (default cublas, the product's way
  # on cuda; e.g. "pieces cublas"): the cuda rows once per QPA_MATMUL way, each in its own process (and its own
  # warm-up), bench_cuda.md for pieces (cubecl's matmul) and bench_cuda_WAY.md for the others (latest.csv's
  # device `cuda_WAY`). QPA_GRAPHS (default 1): the cuda rows with the update's CUDA graph (1, the product's
  # default; tag suffix `_graph`) and/or without it (0: QPA_CUDA_GRAPH=0, eager), each in its own process.
  # QPA_FUSED_WAYS (default: the build's default, lt): the cuda rows once per QPA_FUSED_RELU way (e.g. "lt mlp"),
  # each in its own process; a way other than lt adds `_relu<way>` to the tag.
  # What the CUDA backend loads (the driver, NVRTC, cuBLAS, the headers) is listed first: the error qpa prints
  # where one is missing says the same.
  cuda_install

  # QPA_PIPELINED (default 1; 0 leaves them out): each SAC row also with its updates queued back to back and one
  # read-back at the end, on both sides (`--pipelined`: latest.csv's sac_update_pipelined rows)
  pipe=(); [ "${QPA_PIPELINED:-1}" = 1 ] && pipe=(--pipelined)
  timeout "${QPA_TORCH_S:-150}" python bench/torch_sac.py --runs $(echo "${QPA_RUNS:-1,5,15,45}" | tr , ' ') --procs 1 --iters 20 \
    "${pipe[@]}" --out "$OUT/torch.json" > "$OUT/torch.log" 2>&1
  if [ -n "${QPA_REWARD:-}" ]; then
    timeout "${QPA_TORCH_REWARD_S:-90}" python bench/torch_reward.py --runs 1 5 15 --out "$OUT/torch_reward.json" > "$OUT/torch_reward.log" 2>&1
  fi
  reward=(--no-reward); [ -n "${QPA_REWARD:-}" ] && reward=()
  [ -n "${QPA_COMPILE_LOG:-}" ] && cubecl_logs
  for d in ${QPA_DEVICES:-cuda vulkan}; do
    ways=(pieces); [ "$d" = cuda ] && ways=(${QPA_MATMULS:-cublas})
    graphs=(0); [ "$d" = cuda ] && graphs=(${QPA_GRAPHS:-1})
    relus=(lt); [ "$d" = cuda ] && relus=(${QPA_FUSED_WAYS:-lt})
    for way in "${ways[@]}"; do
      for graph in "${graphs[@]}"; do
       for relu in "${relus[@]}"; do
        tag=$d; [ "$way" != pieces ] && tag=${d}_$way
        [ "$graph" = 1 ] && tag=${tag}_graph
        [ "$relu" = lt ] || tag=${tag}_relu$relu
        ( export QPA_MATMUL=$way QPA_CUDA_GRAPH=$graph QPA_FUSED_RELU=$relu
          [ "${QPA_WARM_S:-0}" -gt 0 ] && warm_kernels "$QPA_WARM_S" "$d" "$tag"
          timeout "${QPA_COMPARE_S:-150}" python -m qpa bench --device "$d" --runs "${QPA_RUNS:-1,5,15,45}" --iters "${QPA_SAC_ITERS:-10}" \
            --precision "$(echo ${QPA_PRECISION:-f32 bf16 f16} | tr ' ' ,)" "${reward[@]}" "${pipe[@]}" --matmul 4096 --row-cap-s "${QPA_ROW_CAP_S:-4}" \
            --out "$OUT/bench_$tag.md" "$@" 2>&1 | stamp > "$OUT/bench_$tag.log" )
       done
      done
    done
  done
  if [ -n "${QPA_CHECK_CPU:-}" ]; then
    # (with the update's CUDA graph when QPA_GRAPHS asks for it: the check's own trajectory then replays it)
    graph=0; [[ " ${QPA_GRAPHS:-1} " == *" 1 "* ]] && graph=1
    QPA_CUDA_GRAPH=$graph dev=cuda start_check "${QPA_CHECK_S:-120}"; wait "$check"
  fi
  rm -f cubecl.toml
  python bench/latest.py --out "$OUT/latest.csv" --commit "${QPA_COMMIT:-unknown}" "$OUT" 2>&1 | tee "$OUT/latest.log"
  ;;
cublas)
  # cuBLAS for the networks' matmuls (QPA_MATMUL=cublas, kernels/src/cublas), in one call on one card (~9 min
  # with the defaults, inside a call's 10):
  # 1. products and gradients against float64 on the host (`--matmul-scan`, f32 and bf16; cuBLAS's as given, with
  #    `a` a transposed view and with `b` one slot broadcast, then burn's matmul and in pieces where it differs)
  #    at the networks' shapes (QPA_MATMUL_SHAPES: the twin critics' hidden, last and first layers and the actor's
  #    first at R = 15, the reward model's layers at 15 runs x 3 members, one past 65,535 rows), QPA_SCAN_S
  # 2. the SAC update with cuBLAS against the CPU backend from the same start (`--check-cpu QPA_CHECK_CPU`, default
  #    100 updates, f32, R = 3 at 256x2, then the reward model), QPA_CHECK_S
  #    (the cuBLAS libraries this process loaded: each report's "cuBLAS mapped from" line, one path each)
  # 3. the SAC rows at QPA_RUNS (default 15) and QPA_PRECISION (default "bf16 f32") with cuBLAS (QPA_CUBLAS_S),
  #    then with the default way (pieces, cubecl's matmul: minutes of compiles and autotune without a carried
  #    kernel cache; QPA_PIECES_S), bench_cuda_cublas.md and bench_cuda.md; PyTorch's rows; latest.csv
  cuda_install
  QPA_MATMUL=cublas timeout "${QPA_SCAN_S:-110}" python -m qpa bench --device cuda --runs 1 --iters 1 --precision f32,bf16 --matmul 256 \
    --matmul-scan "${QPA_MATMUL_SHAPES:-30x1024x1024x1024,30x1024x1024x1,30x1024x30x1024,15x1024x24x1024,45x12800x30x256,45x12800x256x256,45x12800x256x1,9x7282x256x1}" \
    --out "$OUT/matmul_scan_cublas.md" 2>&1 | stamp > "$OUT/matmul_scan_cublas.log"
  QPA_MATMUL=cublas timeout "${QPA_CHECK_S:-90}" python -m qpa bench --device cuda --runs 1 --iters 3 --precision f32 --no-sac --matmul 256 \
    --check-cpu "${QPA_CHECK_CPU:-100}" --out "$OUT/check_cpu_cublas.md" 2>&1 | stamp > "$OUT/check_cpu_cublas.log"
  for way in cublas pieces; do
    tag=cuda; limit=${QPA_PIECES_S:-120}
    [ "$way" = cublas ] && tag=cuda_cublas && limit=${QPA_CUBLAS_S:-150}
    QPA_MATMUL=$way timeout "$limit" python -m qpa bench --device cuda --runs "${QPA_RUNS:-15}" --iters "${QPA_SAC_ITERS:-10}" \
      --precision "$(echo ${QPA_PRECISION:-bf16 f32} | tr ' ' ,)" --no-reward --matmul 4096 --row-cap-s "${QPA_ROW_CAP_S:-4}" \
      --out "$OUT/bench_$tag.md" "$@" 2>&1 | stamp > "$OUT/bench_$tag.log"
  done
  timeout "${QPA_TORCH_S:-60}" python bench/torch_sac.py --runs $(echo "${QPA_RUNS:-15}" | tr , ' ') --procs 1 --iters 20 --out "$OUT/torch.json" > "$OUT/torch.log" 2>&1
  python bench/latest.py --out "$OUT/latest.csv" --commit "${QPA_COMMIT:-unknown}" "$OUT" 2>&1 | tee "$OUT/latest.log"
  ;;
bench)
  timeout 110 python bench/torch_sac.py --runs 1 5 15 45 --procs 1 15 --iters 20 --out "$OUT/torch.json" > "$OUT/torch.log" 2>&1
  timeout 90 python bench/torch_reward.py --runs 1 5 15 --out "$OUT/torch_reward.json" > "$OUT/torch_reward.log" 2>&1
  timeout "${QPA_BENCH_S:-420}" python -m qpa bench --device "$dev" --runs 1,5,15,45 --iters 10 --precision f32,f16 --micro \
    --row-cap-s 4 --matmul 4096 --check-cpu 300 --out "$OUT/bench.md" "$@" 2>&1 | stamp > "$OUT/bench.log"
  ;;
micro)
  cubecl_logs
  (while sleep 2; do echo "$(date +%s) $(wc -l < "$OUT/compile.log" 2>/dev/null) $(wc -l < "$OUT/autotune.log" 2>/dev/null)"; done) > "$OUT/rate.txt" &
  sampler=$!
  timeout 400 python -m qpa bench --device "$dev" --runs 15 --iters 8 --precision f16,f32 --micro --row-cap-s 4 \
    --no-reward --matmul 2048 --check-cpu 300 --out "$OUT/bench.md" "$@" 2>&1 | stamp > "$OUT/bench.log"
  kill $sampler
  rm -f cubecl.toml
  gzip -9 "$OUT"/compile.log "$OUT"/autotune.log
  ;;
cache)
  # Does a second process at the same precision start fast from the first's kernel cache? A fresh process
  # spent 187-190 s before its first paper-size update, per precision and new shape (H100,
  # bench/results/2026-12-12-h100-first-call-and-humanoid-env.md).
  rm -rf /tmp/qpa-kernels /tmp/qpa-jax "$HOME/.cache/nvidia"
  for pass in cold warm; do
    /usr/bin/time -f "%e s wall" -o "$OUT/time_$pass.txt" timeout "${QPA_PASS_S:-270}" python -m qpa bench --device "$dev" \
      --runs 15 --iters 10 --precision f16 --no-reward --matmul 2048 --row-cap-s 5 --out "$OUT/bench_$pass.md" "$@" 2>&1 | stamp > "$OUT/bench_$pass.log"
  done
  du -sh /tmp/qpa-kernels "$HOME/.cache/nvidia" > "$OUT/cache_size.txt" 2>&1
  ;;
reward)
  # the reward-model minibatch and whole-buffer relabel (500k transitions per run) rows alone (no SAC rows),
  # R = 1, 5, 15, at each of QPA_PRECISION (default f32); then the f16 SAC rows at QPA_RUNS (default 15)
  # timed over QPA_SAC_ITERS calls (H200, bench/results/2026-12-13-h200-f16-iteration-and-reward.md: 5 calls gave
  # 41.5 ms, where a whole training step of the same 15 runs took 19.6 ms). QPA_RUNS=240,480 makes those rows
  # the largest-R measurement: each row saves itself with its device memory before the next, larger one, which
  # may run out of memory
  # the PyTorch baseline of the same two workloads first (batched bmm and the reference's loop over runs)
  timeout "${QPA_TORCH_REWARD_S:-120}" python bench/torch_reward.py --runs 1 5 15 --out "$OUT/torch_reward.json" > "$OUT/torch_reward.log" 2>&1
  # (the reward model keeps f32 operands at every precision: one pass is enough)
  # (QPA_MATMUL_WAYS="pieces burn": each row set once per way of the f32 matmuls, side by side;
  # QPA_REWARD_ENVS="QPA_FUSED_LEAKY=0 QPA_FUSED_LEAKY=1": once per setting, one process each, into
  # reward_<precision>_<VAR>_<value>.md; QPA_REWARD_RUNS, default 1,5,15; QPA_REWARD_ITERS, default 10)
  for prec in ${QPA_PRECISION:-f32}; do for way in ${QPA_MATMUL_WAYS:-}""; do for setting in ${QPA_REWARD_ENVS:-default}; do
    tag=$prec${way:+_$way}; [ "$setting" = default ] || tag=${tag}_${setting/=/_}
    vars=(); [ -n "$way" ] && vars+=(QPA_MATMUL="$way"); [ "$setting" = default ] || vars+=("$setting")
    env "${vars[@]}" timeout "${QPA_REWARD_S:-170}" python -m qpa bench --device "$dev" --runs "${QPA_REWARD_RUNS:-1,5,15}" \
      --iters "${QPA_REWARD_ITERS:-10}" --precision "$prec" --no-sac --matmul 1024 --out "$OUT/reward_$tag.md" 2>&1 | stamp > "$OUT/reward_$tag.log"
    pack_so_far "reward_$tag.*"
  done; done; done
  # QPA_CHECK_CPU=N: then, in its own process (QPA_CHECK_S, default 90 s), the device at f32 against the CPU
  # backend from the same start over N SAC updates and N/4 reward minibatches a member count (`--check-cpu`, saved before
  # the R = 1 reward rows that follow it, which the limit may cut), after the reward stage's rows so that
  # their kernels are in the kernel cache
  # QPA_CHECK_BESIDE=1: the check runs beside the SAC rows instead of before them (its numbers do not depend on
  # what else the box runs; the rows' speeds share the box's cores with its CPU side meanwhile)
  check=
  if [ -n "${QPA_CHECK_CPU:-}" ]; then
    start_check "${QPA_CHECK_S:-90}"
    [ -n "${QPA_CHECK_BESIDE:-}" ] || { wait "$check"; check=; }
  fi
  # (QPA_REWARD_SAC=0 leaves the f16 SAC rows out)
  [ "${QPA_REWARD_SAC:-1}" = 1 ] && sac_f16_rows "${QPA_BENCH_S:-220}" "${QPA_SAC_ITERS:-60}"
  if [ -n "$check" ]; then wait "$check"; fi
  ;;
scan)
  # the reward model's predictions on the device against the CPU backend's at QPA_SCAN_ROWS row counts,
  # whole, op by op and in 1k/2k/4k chunks (`qpa bench --predict-scan`; on an H200 10k rows differed where
  # 1k agreed: bench/results/2026-12-21-h200-matmul-past-65535-rows.md)
  timeout "${QPA_BENCH_S:-200}" python -m qpa bench --device "$dev" --runs 1 --iters 1 --precision f32 --matmul 256 \
    --predict-scan "${QPA_SCAN_ROWS:-1000,1024,2048,3200,4096,5000,8192,10000,16384,20000}" --out "$OUT/scan.md" 2>&1 | stamp > "$OUT/scan.log"
  ;;
matvec)
  # batched matmuls and their gradients against float64 on the host (`--matmul-scan`, f32 and f16; over
  # 32,768 rows burn's matmul and ours in pieces) at the shapes past slots x rows = 65,535 and at the networks'
  # (the reward model at R = 15 x 3 members, SAC at R = 45, 64, 128); with QPA_CHECK_CPU=N the device-vs-CPU
  # check beside it; then QPA_BALANCED_SHAPES with burn's matmul alone under cubecl's `balanced` autotune
  # level (a kernel cache of its own: does the level's choice of kernel decide it?); then the predict scan
  # under each QPA_MATMUL way in QPA_MATMUL_WAYS (none by default)
  check=
  [ -n "${QPA_CHECK_CPU:-}" ] && start_check "${QPA_CHECK_S:-200}"
  timeout "${QPA_BENCH_S:-150}" python -m qpa bench --device "$dev" --runs 1 --iters 1 --precision f32,f16 --matmul 256 \
    --matmul-scan "${QPA_MATMUL_SHAPES:-9x7282x256x1,45x12800x256x1,45x12800x30x256,45x12800x256x256,90x1024x1024x1,64x1024x1024x12,256x1024x256x1,90x1024x1024x1024}" \
    --out "$OUT/matmul_scan.md" 2>&1 | stamp > "$OUT/matmul_scan.log"
  if [ -n "${QPA_BALANCED_SHAPES-x}" ]; then
    QPA_MATMUL=burn CUBECL_AUTOTUNE_LEVEL=balanced QPA_KERNEL_CACHE=/tmp/qpa-kernels-balanced timeout "${QPA_BALANCED_S:-80}" \
      python -m qpa bench --device "$dev" --runs 1 --iters 1 --precision f32 --matmul 256 \
      --matmul-scan "${QPA_BALANCED_SHAPES:-9x7282x256x1,45x12800x256x1,45x12800x30x256}" --out "$OUT/matmul_scan_balanced.md" 2>&1 | stamp > "$OUT/matmul_scan_balanced.log"
  fi
  for way in ${QPA_MATMUL_WAYS:-}; do
    QPA_MATMUL=$way timeout "${QPA_SCAN_S:-60}" python -m qpa bench --device "$dev" --runs 1 --iters 1 --precision f32 --matmul 256 \
      --predict-scan "${QPA_SCAN_ROWS:-5000,8192,16384,20000}" --out "$OUT/scan_$way.md" 2>&1 | stamp > "$OUT/scan_$way.log"
  done
  if [ -n "$check" ]; then wait "$check"; fi
  ;;
sac)
  # one short process: the SAC rows alone at QPA_RUNS (default 15) and QPA_PRECISION (default f32), a small
  # matmul row first; fits a call's last few minutes (a fresh process's first paper-size update: ~190 s)
  timeout "${QPA_BENCH_S:-300}" python -m qpa bench --device "$dev" --runs "${QPA_RUNS:-15}" --iters "${QPA_SAC_ITERS:-5}" --precision "${QPA_PRECISION:-f32}" \
    --no-reward --matmul 1024 --row-cap-s "${QPA_ROW_CAP_S:-3}" --out "$OUT/bench.md" "$@" 2>&1 | stamp > "$OUT/bench.log"
  ;;
profile)
  # every kernel of one SAC update at QPA_RUNS (default 15), cuBLAS's and a CUDA graph's included, from CUPTI
  # (bench/profile_update.py), at each of QPA_PRECISION (default tf32), QPA_GRAPHS (default 1: the graph; 0:
  # eager) and QPA_FUSED (default "lt kernel 0": a hidden layer's bias and ReLU in the product's cuBLASLt
  # epilogue, as one kernel after it, as burn's ops; `mlp` the whole MLP as one op: QPA_FUSED_RELU), one
  # fresh process each for at most QPA_BENCH_S seconds; with QPA_CHECK_CPU=N the device-vs-CPU check after them
  # (QPA_PROFILE_UPDATE=0 leaves the update's profile out: the iteration's alone)
  [ "${QPA_PROFILE_UPDATE:-1}" = 1 ] && for prec in ${QPA_PRECISION:-tf32}; do for g in ${QPA_GRAPHS:-1}; do for f in ${QPA_FUSED:-lt kernel 0}; do
    tag=${prec}_graph${g}_fused$f
    QPA_CUDA_GRAPH=$g QPA_FUSED_RELU=$f timeout "${QPA_BENCH_S:-200}" python bench/profile_update.py --runs "${QPA_RUNS:-15}" \
      --precision "$prec" --out "$OUT/update_kernels_$tag.md" --csv "$OUT/update_kernels_$tag.csv" "$@" 2>&1 \
      | grep --line-buffered -v '^Failed to import' | stamp > "$OUT/profile_$tag.log"
    pack_so_far "update_kernels_$tag.*" "profile_$tag.log"
  done; done; done
  # QPA_PROFILE_ITERATION=1: then the same for one steady step of the iteration stage's training (walker_walk
  # QPA, 15 runs, its overrides): two trainings of 100 and 300 steady steps, at most QPA_ITERATION_S seconds;
  # the longer one's last 200 ms of device work beside its host step trace in timeline_<precision>.{device,host}.csv
  if [ -n "${QPA_PROFILE_ITERATION:-}" ]; then
    for prec in ${QPA_PRECISION:-tf32}; do
      timeout "${QPA_ITERATION_S:-420}" python bench/profile_update.py --precision "$prec" --iteration configs/walker_walk_qpa.toml \
        --iteration-set 'sweep.query.max_feedback=[100,200,300]' --iteration-set "env.backend=\"${QPA_ENV_BACKEND:-auto}\"" \
        --iteration-set pebble.unsup_steps=${QPA_ITERATION_WARMUP:-500} --iteration-set run.seed_steps=${QPA_ITERATION_WARMUP:-500} --steps "${QPA_PROFILE_STEPS:-100,300}" \
        --out "$OUT/step_kernels_$prec.md" --csv "$OUT/step_kernels_$prec.csv" --timeline "$OUT/timeline_$prec" 2>&1 \
        | grep --line-buffered -v '^Failed to import' | stamp > "$OUT/profile_step_$prec.log"
      pack_so_far "step_kernels_$prec.*" "timeline_$prec.*" "profile_step_$prec.log"
    done
  fi
  # QPA_PROFILE_REWARD=1: then the same for one reward-model minibatch at QPA_RUNS (f32)
  if [ -n "${QPA_PROFILE_REWARD:-}" ]; then
    timeout "${QPA_BENCH_S:-200}" python bench/profile_update.py --reward --runs "${QPA_RUNS:-15}" \
      --out "$OUT/reward_kernels.md" --csv "$OUT/reward_kernels.csv" 2>&1 \
      | grep --line-buffered -v '^Failed to import' | stamp > "$OUT/profile_reward.log"
  fi
  if [ -n "${QPA_CHECK_CPU:-}" ]; then start_check "${QPA_CHECK_S:-200}"; wait "$check"; fi
  ;;
autotune)
  # cubecl's autotune level: the f16 SAC row at R = 15 under each of QPA_AUTOTUNE_LEVELS (default "minimal
  # balanced"), one fresh process each, with a kernel cache and a driver pipeline cache of its own (neither
  # reads the other's tuning nor a carried cache; that NVIDIA's Vulkan driver honours
  # __GL_SHADER_DISK_CACHE_PATH is assumed, not checked: it matters to the first-call times only). Every
  # other stage runs at `minimal` to keep first calls short, and a 4096² f16 matmul on an H100 ran 24 TFLOP/s
  # there against 116 at cubecl's default (bench/results/2026-12-12-h100-first-call-and-humanoid-env.md).
  for level in ${QPA_AUTOTUNE_LEVELS:-minimal balanced}; do
    t0=$(date +%s)
    CUBECL_AUTOTUNE_LEVEL=$level QPA_KERNEL_CACHE=/tmp/qpa-kernels-$level __GL_SHADER_DISK_CACHE_PATH=/tmp/nv-cache-$level \
      timeout "${QPA_BENCH_S:-250}" python -m qpa bench --device "$dev" --runs 15 --iters "${QPA_SAC_ITERS:-30}" --precision f16 \
      --no-reward --matmul 4096 --row-cap-s "${QPA_ROW_CAP_S:-10}" --out "$OUT/autotune_$level.md" "$@" 2>&1 | stamp > "$OUT/autotune_$level.log"
    echo "$level: $(( $(date +%s) - t0 )) s wall" >> "$OUT/autotune_wall.txt"
  done
  ;;
iteration)
  # the whole-iteration row and the walker_walk-100 projection: 3 budgets x 5 seeds batched, physics on
  # QPA_ENV_BACKEND (default auto: the cpu backend on every core at 15 environments; mjx measured in
  # bench/results/2026-12-13-h200-iteration.md),
  # the networks at each of QPA_PRECISION (f32, f16, bf16; several one after another, each in its own
  # process with QPA_BENCH_S); seed steps and unsupervised pretraining shortened so the warm-up run fits
  # the call (H200, mjx: seed 1000 + unsupervised 1000 + 300 steps did not fit 535 s on a cold box; 500 + 500 +
  # 100 took 229 s on a warm one, bench/results/2026-12-13-h200-iteration.md)
  # QPA_ITERATION_WARMUP: the seed steps and the unsupervised pretraining's steps before the timed ones (default
  # 500 each); extra args go to `qpa bench` (e.g. --iteration-set env.threads=8).
  # QPA_ITERATION_ENVS="QPA_ENV_OVERLAP=0 QPA_ENV_OVERLAP=1": each precision once per setting, one process each,
  # side by side, into iteration_<precision>_<VAR>_<value>.md (e.g. QPA_ACT_GRAPH=1 QPA_ACT_GRAPH=0: the policy's
  # forward pass as a CUDA graph or not); every process writes its step trace (QPA_STEP_TRACE) beside it
  for prec in ${QPA_PRECISION:-f32}; do for setting in ${QPA_ITERATION_ENVS:-default}; do
    tag=$prec; [ "$setting" = default ] || tag=${prec}_${setting/=/_}
    vars=(QPA_STEP_TRACE="$OUT/step_trace_$tag.csv"); [ "$setting" = default ] || vars+=("$setting")
    env "${vars[@]}" timeout "${QPA_BENCH_S:-540}" python -m qpa bench --device "$dev" --runs 15 --iters 5 --precision "$prec" --no-reward \
      --matmul 1024 --row-cap-s 3 --iteration configs/walker_walk_qpa.toml --iteration-set 'sweep.query.max_feedback=[100,200,300]' \
      --iteration-set "env.backend=\"${QPA_ENV_BACKEND:-auto}\"" --iteration-set pebble.unsup_steps=${QPA_ITERATION_WARMUP:-500} --iteration-set run.seed_steps=${QPA_ITERATION_WARMUP:-500} \
      --iteration-steps "${QPA_ITERATION_STEPS:-200}" --out "$OUT/iteration_$tag.md" "$@" 2>&1 \
      | grep --line-buffered -v '^Failed to import' | stamp > "$OUT/iteration_$tag.log"
    pack_so_far "iteration_$tag.*" "step_trace_$tag.csv"
  done; done
  ;;
env)
  tasks=("$@"); [ ${#tasks[@]} -gt 0 ] || tasks=(quadruped_walk walker_run quadruped_run)
  # QPA_ENV_BATCHES="64 1024" narrows the batch sizes when a call has less time left
  batches=(${QPA_ENV_BATCHES:-15 64 1024 8192})
  # Compiling is most of this stage (30-110 s per task and batch, one CPU core each): first every task and
  # batch compiles in its own process side by side into JAX's persistent cache (their compile times, under
  # that contention, gathered in compile.log, each with its exit status: a compile cut by QPA_COMPILE_S
  # leaves the measuring process to compile that one cold), then one process measures alone, loading the
  # programs from the cache
  start_compiles "${QPA_COMPILE_S:-300}" "" "${tasks[@]}" -- "${batches[@]}"
  gather_compiles
  timeout "${QPA_ENV_S:-300}" python -m jax_env.bench --tasks "${tasks[@]}" --batches "${batches[@]}" --steps 20 \
    --cpu-threads 1 0 --cpu-max-batch "${QPA_CPU_MAX_BATCH:-1024}" --cpu-serial-max-batch 64 --out "$OUT/env.json" 2>&1 | grep --line-buffered -v '^Failed to import' | stamp > "$OUT/env.log"
  ;;
precision)
  # (~7 min) MJX at JAX's default matmul precision (TF32 on the H100: the GPU
  # env rows of 2026-12-12 in bench/results/) against `highest` (jax_env's setting): env rows of the tasks (default
  # walker_walk, cheetah_run) at QPA_ENV_BATCHES (default 64 1024 8192), then the walker's divergences
  # (bench/divergence.py, B = 1024, five action policies, 1000 steps) at each precision, one after another
  tasks=("$@"); [ ${#tasks[@]} -gt 0 ] || tasks=(walker_walk cheetah_run)
  batches=(${QPA_ENV_BATCHES:-64 1024 8192})
  for prec in highest default; do start_compiles "${QPA_COMPILE_S:-200}" $prec "${tasks[@]}" -- "${batches[@]}"; done
  gather_compiles
  for prec in highest default; do
    JAX_DEFAULT_MATMUL_PRECISION=$prec timeout "${QPA_ENV_S:-90}" python -m jax_env.bench --tasks "${tasks[@]}" --batches "${batches[@]}" \
      --steps 20 --cpu-max-batch 0 --out "$OUT/env_$prec.json" 2>&1 | grep --line-buffered -v '^Failed to import' | stamp > "$OUT/env_$prec.log"
  done
  for prec in highest default; do
    JAX_DEFAULT_MATMUL_PRECISION=$prec timeout "${QPA_DIV_S:-110}" python bench/divergence.py --tasks walker_walk --solvers fast \
      --batch 1024 --steps 1000 --out "$OUT/divergence_$prec.jsonl" > "$OUT/divergence_$prec.log" 2>&1
  done
  ;;
train)
  # the sweep's folder (QPA_SWEEP_DIR: elsewhere, e.g. bench/train_stage_on_cpu.sh's temporary one) and its
  # logs' snapshot folder beside it, emptied: an earlier call's logs came back with that call
  sw=$(realpath -m "${QPA_SWEEP_DIR:-/tmp/sweep}")
  rm -rf "$sw"-logs
  # the group processes' command lines (distribute.rs starts each as `qpa sweep --quiet --resume DIR --group N`)
  groups="qpa sweep --quiet --resume $sw"
  # A warm box keeps /tmp between calls: a later call resumes the sweep where SIGTERM (from `timeout`, well
  # inside the call's limit) checkpointed it. Extra args go to a new sweep (e.g. --set env.backend=mjx).
  # QPA_TRAIN_WORKERS=3: three groups (e.g. the three methods of issue 7) train side by side in their own
  # processes on the one GPU, so each reaches the same step; QPA_PRECISION: the networks' matmul operands
  par=(); [ -n "${QPA_TRAIN_WORKERS:-}" ] && par=(--workers "$QPA_TRAIN_WORKERS")
  par+=(--matmul-precision "${QPA_PRECISION:-f32}")
  if [ -f "$sw"/sweep.toml ]; then
    cmd=(sweep --resume "$sw")
  else
    # QPA_TRAIN_CONFIGS: other configs instead (e.g. issue 10's "configs/walker_walk_qpa.toml
    # configs/walker_walk_prefppo.toml configs/walker_walk_mrn.toml configs/walker_walk_rune.toml" with no
    # budget sweep: QPA_TRAIN_SETS=""); each method is its own group, trained one after the other
    cfgs=(); for c in ${QPA_TRAIN_CONFIGS:-configs/walker_walk_qpa.toml}; do cfgs+=(--config "$c"); done
    sets=(); [ -n "${QPA_TRAIN_SETS-x}" ] && sets=(--set "${QPA_TRAIN_SETS:-sweep.query.max_feedback=[100,200,300]}")
    # QPA_CHECKPOINT_EVERY (steps a run, default 5000, ~2 min at paper sizes): a group still inside a long
    # session when the grace after SIGTERM ends is killed (SURF's reward training took 114-134 s in
    # bench/results/2026-12-22-h100-cheetah-sweep.md) and loses only the steps since its last checkpoint.
    # Checkpoints keep the stored transitions, not the replay's capacity: ~0.3 GB for 5 paper-size runs at step
    # 50k, mostly networks and Adam.
    cmd=(sweep "${cfgs[@]}" --checkpoint-every "${QPA_CHECKPOINT_EVERY:-5000}" --out "$sw" "${sets[@]}" "$@")
  fi
  # what comes back is at most 8 files: the runs' logs as one archive, with each group's log (the last
  # 200 lines: why a group failed) and any run's error.txt. It is
  # rewritten every minute while the sweep trains, so a call killed at its limit (no exit trap runs then)
  # still brings back the runs as they were a minute before.
  snapshot_runs() {
    [ -f "$sw"/sweep.toml ] || return 0
    mkdir -p "$sw"-logs
    # at each snapshot, whether the groups' processes are busy or waiting (CPU %, state, threads) and what the
    # card holds per process: tells a stuck group from a slow one (as SURF and MRN after a resume in
    # results/walker_walk-100-h100-2026-12-13-short-schedule/)
    # (and each group's children, its env workers: a group waiting on a worker looks idle too)
    { echo "== $(date +%s)"; command -v ps pgrep > /dev/null || echo "no ps or pgrep here"
      ps -eo pid,ppid,stat,pcpu,rss,nlwp,etimes,args --sort=-pcpu | grep -E 'qpa (sweep|train)|PID' | grep -v grep | cut -c1-200
      for p in $(pgrep -f "$groups"); do
        echo "threads of $p by state: $(ps -L -o stat= -p "$p" | cut -c1 | sort | uniq -c | tr -s ' \n' ' ')"
        ps -o pid=,stat=,pcpu=,rss=,args= --ppid "$p" | cut -c1-160 | sed "s/^/  child of $p: /"
      done
      nvidia-smi --query-compute-apps=pid,used_memory --format=csv,noheader 2>/dev/null
      nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader 2>/dev/null; } >> "$sw"-logs/ps.log
    for g in "$sw"/.checkpoints/group-*.log; do [ -f "$g" ] && tail -n 200 "$g" > "$sw-logs/$(basename "$g")"; done
    (cd "$sw" && tar -czf "$OUT/runs.tar.gz.part" --exclude=.checkpoints --exclude='*.ckpt' $(ls */*.csv */config.toml 2>/dev/null) sweep.toml \
      $(ls */error.txt 2>/dev/null) -C "$sw"-logs .) && mv "$OUT/runs.tar.gz.part" "$OUT/runs.tar.gz"
  }
  # trains for $1 seconds with the rest as qpa's arguments, snapshotting the runs every QPA_SNAPSHOT_S seconds
  # (default 60; stopped by a flag file, not a kill: a snapshot in flight finishes before the last one starts).
  # A group that has not checkpointed and stopped QPA_STOP_GRACE_S (default 90) after the SIGTERM is killed,
  # with the sweep's process: a stuck group would otherwise hold the log pipe open to the call's limit, and
  # the caches and results archive would be lost with the call.
  train_for() {
    local s=$1; shift
    local every=${QPA_SNAPSHOT_S:-60} grace=${QPA_STOP_GRACE_S:-90}
    rm -f "$sw".snapshots-stop
    (n=0; until [ -f "$sw".snapshots-stop ]; do sleep 1; n=$((n + 1)); [ $((n % every)) -eq 0 ] && snapshot_runs; done) &
    local snapshots=$!
    (sleep $((s + grace)) && { echo "$(date +%s) groups still running $grace s after the SIGTERM: killed"; pkill -KILL -f "$groups"; } >> "$OUT/sweep.log") &
    local watchdog=$!
    # (without the line MJX prints in each dm_control worker where MuJoCo Warp is missing: ~60 a call)
    timeout -s TERM -k "$grace" "$s" python -m qpa "$@" "${par[@]}" --device "$dev" --quiet 2>&1 | grep --line-buffered -v '^Failed to import' \
      | stamp >> "$OUT/sweep.log"
    kill $watchdog 2>/dev/null
    touch "$sw".snapshots-stop; wait $snapshots
    snapshot_runs
  }
  # QPA_CHECK_CPU=N: the device-vs-CPU check (as the reward stage's, f32, R = 1, N SAC updates, QPA_CHECK_S
  # seconds) beside the sweep, in its own process: its numbers do not depend on what else the box runs, and
  # it costs the sweep some of the box's cores for that long instead of a call of its own
  check=
  if [ -n "${QPA_CHECK_CPU:-}" ]; then
    start_check "${QPA_CHECK_S:-230}"
  fi
  train_for "${QPA_TRAIN_S:-480}" "${cmd[@]}"
  if [ -n "$check" ]; then wait "$check"; fi
  # QPA_TRAIN_RESUME_S: then, in the same call, `sweep --resume` for that many seconds in fresh processes
  # (what a second call on the warm box does, without a second call's start and idle-window risk); the first
  # part's group logs stay in the runs archive as first-group-N.log. QPA_RESUME_DEVICE (e.g. cuda after
  # QPA_DEVICE=vulkan): the resumed part's networks on that device instead (a checkpoint holds host values)
  if [ "${QPA_TRAIN_RESUME_S:-0}" -gt 0 ] && [ -f "$sw"/sweep.toml ]; then
    for g in "$sw"-logs/group-*.log; do [ -f "$g" ] && mv "$g" "$sw-logs/first-$(basename "$g")"; done
    dev=${QPA_RESUME_DEVICE:-$dev}
    echo "resume in the same call on $dev: $QPA_TRAIN_RESUME_S s" | stamp >> "$OUT/sweep.log"
    train_for "$QPA_TRAIN_RESUME_S" sweep --resume "$sw"
  fi
  # QPA_SAC_S: then, with the card to itself, the f16 SAC rows at QPA_RUNS (e.g. 240,480: the largest R) for
  # that many seconds
  if [ -n "${QPA_SAC_S:-}" ]; then
    sac_f16_rows "$QPA_SAC_S" "${QPA_SAC_ITERS:-3}"
  fi
  # QPA_KERNELS_S: then, for that many seconds, the kernels of one f16 SAC update at R = 5, the groups'
  # shapes (kernels the sweep compiled, in the kernel cache), then the floor's (bench --kernels);
  # QPA_KERNELS_ARGS adds arguments (e.g. --adam-kernel: the Adam kernel's check and timings first)
  if [ -n "${QPA_KERNELS_S:-}" ]; then
    timeout "$QPA_KERNELS_S" python -m qpa bench --device "$dev" --runs 5 --iters 10 --precision f16 --no-reward --kernels ${QPA_KERNELS_ARGS:-} \
      --matmul 1024 --row-cap-s 5 --out "$OUT/kernels.md" 2>&1 | stamp > "$OUT/kernels.log"
  fi
  ;;
mlp)
  # (~2 min) the whole ReLU MLP as one op (QPA_FUSED_RELU=mlp, kernels/src/cublas/mlp.rs) and the other ways of
  # running hidden layers against burn's ops on the card: output and every gradient at the twin critics', the
  # actor's and a three-hidden-layer MetaWorld network's shapes (QPA_MLP_SHAPES), f32, tf32 and bf16
  # (`--mlp-scan`), then the SAC update against the CPU backend from the same start (`--check-cpu
  # QPA_CHECK_CPU`, default 60 updates) with the way QPA_FUSED_RELU names (default lt), then the reward model with
  # QPA_FUSED_LEAKY=1 against the CPU backend and its rows at R = 15
  cuda_install
  QPA_MATMUL=cublas timeout "${QPA_SCAN_S:-150}" python -m qpa bench --device cuda --runs 1 --iters 1 --precision f32,tf32,bf16 --matmul 256 \
    --mlp-scan "${QPA_MLP_SHAPES:-30x1024x30x1024x2x1,15x1024x24x1024x2x12,6x512x43x256x3x1,4x100x7x200x2x3}" \
    --out "$OUT/mlp_scan.md" 2>&1 | stamp > "$OUT/mlp_scan.log"
  QPA_MATMUL=cublas timeout "${QPA_CHECK_S:-100}" python -m qpa bench --device cuda --runs 1 --iters 3 --precision f32 --no-sac --matmul 256 \
    --check-cpu "${QPA_CHECK_CPU:-60}" --out "$OUT/check_cpu.md" 2>&1 | stamp > "$OUT/check_cpu.log"
  # the reward model's hidden layers with their bias and LeakyReLU in one kernel (QPA_FUSED_LEAKY=1) against the
  # CPU backend: the check's reward-model lines, and its rows beside the ones above
  QPA_MATMUL=cublas QPA_FUSED_LEAKY=1 timeout "${QPA_CHECK_S:-100}" python -m qpa bench --device cuda --runs 15 --iters 3 --precision f32 --no-sac \
    --matmul 256 --check-cpu 3 --out "$OUT/check_cpu_leaky.md" 2>&1 | stamp > "$OUT/check_cpu_leaky.log"
  ;;
probe)
  # cuBLASLt's ReLU bitmask epilogues on this card (kernels/CUBLASLT_RELU_MASK.md, section 5): layout, the bias
  # gradient's axis, what a leading dimension or batch stride that is not a multiple of 128 bits gives, a shared
  # bias (stride 0); built with the box's nvcc against the toolkit's cuBLASLt, else the pip wheel's
  lt=(-lcublasLt)
  if [ ! -e /usr/local/cuda/lib64/libcublasLt.so ]; then
    lib=$(python3 -c 'import nvidia, os; print(os.path.join(list(nvidia.__path__)[0], "cu13", "lib"))' 2>/dev/null)
    lt=(-L"$lib" -l:libcublasLt.so.13 -Xlinker -rpath="$lib")
  fi
  nvcc -O2 -arch=sm_90 -o /tmp/relu_mask bench/probes/cublaslt_relu_mask.cu "${lt[@]}" > "$OUT/probe_build.log" 2>&1
  for a in "200 256 9472 208" "128 128 4736 128" "5 128 4736 5" "200 256 9600 200" "200 200 9600 208" "200 256 9500 208" \
    "200 256 9472 0"; do
    timeout 60 /tmp/relu_mask $a
  done > "$OUT/probe.txt" 2>&1
  ;;
*) echo "unknown stage $stage" >&2; exit 2 ;;
esac
