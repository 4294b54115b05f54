#!/usr/bin/env bash
# The shell of `bench/gpu_call.sh train` on this machine, before device time is spent on it: the stage's own
# lines (taken from gpu_call.sh, not copied) run a short nav2d SURF sweep, stop it at QPA_TRAIN_S, resume it in
# fresh processes for QPA_TRAIN_RESUME_S, and pack the runs archive; a stand-in `python` runs this checkout's
# CPU build of qpa where the stage asks for `python -m qpa ... --device "$dev"` (here cpu). Fails unless the archive has
# both parts' group logs, the second part resumed from where the first stopped, and the processes' ps.log.
# With QPA_CHECK_CPU=N (e.g. 5) the stage's check beside the sweep runs too, and must save its SAC line.
# Usage: bash bench/train_stage_on_cpu.sh [qpa binary] (default $CARGO_TARGET_DIR/debug/qpa, as `cargo test` builds it)
set -euo pipefail
cd "$(dirname "$0")/.."
qpa=${1:-${CARGO_TARGET_DIR:-target}/debug/qpa}
[ -x "$qpa" ] || { echo "no qpa binary at $qpa: build it first (cargo build -p qpa-cli)" >&2; exit 1; }
qpa=$(realpath "$qpa")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/bin" "$work/out"
cat > "$work/bin/python" <<EOF
#!/usr/bin/env bash
[ "\$1" = -m ] && shift 2
exec "$qpa" "\$@"
EOF
chmod +x "$work/bin/python"
{
  echo 'set -uo pipefail'
  echo 'dev=cpu'
  sed -n '/^stamp()/p' bench/gpu_call.sh
  sed -n '/^start_check()/,/^}/p;/^sac_f16_rows()/,/^}/p' bench/gpu_call.sh
  echo 'case train in'
  sed -n '/^train)/,/^  ;;/p' bench/gpu_call.sh
  echo 'esac'
} > "$work/stage.sh"
grep -q 'train_for' "$work/stage.sh" || { echo "gpu_call.sh has no train stage to run" >&2; exit 1; }
# (snapshots every 5 s, so that ps.log sees the groups running; a stage that hangs fails at 300 s, its group
# processes killed)
env -u QPA_KERNELS_S -u QPA_KERNELS_ARGS -u QPA_PRECISION -u QPA_STOP_GRACE_S OUT="$work/out" QPA_SWEEP_DIR="$work/sweep" \
  PATH="$work/bin:$PATH" QPA_TRAIN_CONFIGS=configs/nav2d_surf.toml QPA_TRAIN_SETS="" QPA_TRAIN_WORKERS=1 QPA_SNAPSHOT_S=5 \
  QPA_TRAIN_S="${QPA_TRAIN_S:-20}" QPA_TRAIN_RESUME_S="${QPA_TRAIN_RESUME_S:-15}" \
  timeout -k 10 300 bash "$work/stage.sh" --set run.total_steps=1000000 --set 'run.seeds=[0,1]' \
  || { rc=$?; pkill -KILL -f "$work/sweep"; echo "train stage on the CPU: the stage did not finish (exit $rc)" >&2; exit 1; }
[ -f "$work/sweep/sweep.toml" ] || { echo "train stage on the CPU: the sweep is not in QPA_SWEEP_DIR" >&2; exit 1; }
mkdir "$work/runs" && tar -xzf "$work/out/runs.tar.gz" -C "$work/runs"
fail() { echo "train stage on the CPU: $1" >&2; echo "--- sweep.log" >&2; cat "$work/out/sweep.log" >&2; exit 1; }
first=$(grep -o 'stopped by SIGTERM at step [0-9]*' "$work/runs/first-group-0.log" | grep -o '[0-9]*$') \
  || fail "the first part's group log has no stop (first-group-0.log)"
grep -q "resumed 2 runs at step $first\$" "$work/runs/group-0.log" || fail "the second part did not resume at step $first (group-0.log)"
grep -q 'stopped by SIGTERM at step' "$work/runs/group-0.log" || fail "the second part did not stop with a checkpoint (group-0.log)"
grep -q -- "sweep --quiet --resume $work/sweep" "$work/runs/ps.log" || fail "ps.log never saw a group process"
grep -q '^threads of [0-9]* by state: *[0-9]* [RSD]' "$work/runs/ps.log" || fail "ps.log has no group's thread states"
grep -q '^[0-9]* resume in the same call' "$work/out/sweep.log" || fail "sweep.log does not mark the resume"
# (QPA_CHECK_CPU=N: the device-vs-CPU check beside the sweep, here the CPU against itself, saved its numbers)
if [ -n "${QPA_CHECK_CPU:-}" ]; then
  grep -q '^- SAC, one update from the same state' "$work/out/check_cpu.md" 2>/dev/null \
    || fail "the check beside the sweep saved no SAC line (check_cpu.md; its log: $(tail -n 3 "$work/out/check_cpu.log" 2>/dev/null))"
fi
echo "train stage on the CPU: stopped at step $first, resumed there in fresh processes, both parts' logs and ps.log archived"
