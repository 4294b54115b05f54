#!/usr/bin/env bash
# The regime study of the nav2d motivating example (issue 40, part 2), 30 seeds an arm: does any setting the
# seed paper's text allows show policy-aligned queries ahead of uniform ones? Each regime runs QPA
# (configs/nav2d_paper_qpa.toml) and PEBBLE with uniform queries (configs/nav2d_paper_pebble.toml), one
# binary for all. Usage: run.sh QPA_BINARY OUT_DIR [ARM...] (default: every arm; a finished arm is skipped)
set -euo pipefail
qpa=${1:?the qpa binary}; out=${2:?the output folder}; shift 2
cd "$(dirname "$0")/../.."
source results/arm.sh
uniform=(--quiet --config configs/nav2d_paper_pebble.toml --set 'sweep.query.method=["uniform"]')
qpa_arm=(--quiet --config configs/nav2d_paper_qpa.toml)
# 3,000 random steps before the first query instead of 1,000, the eight sessions still inside the run
# (every 500 steps from step 3,501; 1,500 steps after the last)
seed3000=(--set run.seed_steps=3000 --set run.total_steps=8500)
arms=("$@")
[ ${#arms[@]} -gt 0 ] || arms=(uniform qpa_n3 qpa_n30 qpa_n10_buffer30 seed3000_uniform seed3000_qpa)
for a in "${arms[@]}"; do
  case $a in
    # the baseline with this binary (the other end, QPA at N = 10 and a 10-episode buffer, is in
    # ../nav2d-8-qpa-ablation-cpu-2026-12-24/ from the same binary)
    uniform) base=("${uniform[@]}"); arm uniform ;;
    # QPA's policy-aligned buffer: the last 3 or 30 episodes (the query buffer holding 30), and 10 of 30
    qpa_n3) base=("${qpa_arm[@]}"); arm qpa_n3 --set qpa.policy_aligned_episodes=3 --set query.buffer_episodes=30 ;;
    qpa_n30) base=("${qpa_arm[@]}"); arm qpa_n30 --set qpa.policy_aligned_episodes=30 --set query.buffer_episodes=30 ;;
    qpa_n10_buffer30) base=("${qpa_arm[@]}"); arm qpa_n10_buffer30 --set query.buffer_episodes=30 ;;
    seed3000_uniform) base=("${uniform[@]}"); arm seed3000_uniform "${seed3000[@]}" ;;
    seed3000_qpa) base=("${qpa_arm[@]}"); arm seed3000_qpa "${seed3000[@]}" ;;
    *) echo "run.sh: unknown arm $a" >&2; exit 1 ;;
  esac
done
