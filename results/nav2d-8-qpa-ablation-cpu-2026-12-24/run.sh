#!/usr/bin/env bash
# The ablation from PEBBLE + policy-aligned queries towards QPA on nav2d-8 (configs/nav2d_paper_pebble.toml,
# 30 seeds an arm): each arm adds one part of QPA; pebble_policy_aligned and qpa are the two ends, made with
# the same binary. Usage: run.sh QPA_BINARY OUT_DIR [ARM...] (default: every arm; a finished arm is skipped)
set -euo pipefail
qpa=${1:?the qpa binary}; out=${2:?the output folder}; shift 2
cd "$(dirname "$0")/../.."
source results/arm.sh
pebble=(--quiet --config configs/nav2d_paper_pebble.toml --set 'sweep.query.method=["policy_aligned"]')
qpa_arm=(--quiet --config configs/nav2d_paper_qpa.toml)
arms=("$@")
[ ${#arms[@]} -gt 0 ] || arms=(hybrid single_model qpa_trainer query_buffer_10 pebble_policy_aligned qpa minibatches qpa_minibatches \
  ties_equal ties_skip qpa_ties_equal)
for a in "${arms[@]}"; do
  base=("${pebble[@]}")
  case $a in
    # hybrid replay at QPA's ratio (qpa.hybrid_ratio = 0.5; off by default, the QPA presets turn it on)
    hybrid) arm hybrid --set qpa.hybrid_ratio=0.5 ;;
    # one reward model instead of PEBBLE's ensemble of 3
    single_model) arm single_model --set reward.ensemble=1 ;;
    # QPA's reward trainer and stop rule: 2000 iterations a session, stop at 98 % accuracy
    qpa_trainer) arm qpa_trainer --set 'reward.schedule="iterations"' --set reward.update=2000 --set reward.early_stop_accuracy=0.98 ;;
    # QPA's query buffer: the last 10 episodes instead of 100
    query_buffer_10) arm query_buffer_10 --set query.buffer_episodes=10 ;;
    # the two ends with this binary: PEBBLE + policy-aligned queries as the config has it, and QPA, each
    # with reward_diag.csv (how often r̂ orders 200 fresh pairs as their true returns do, after every
    # session; its own random stream, so training is the same with it on)
    pebble_policy_aligned) arm pebble_policy_aligned --set reward.diagnostic_pairs=200 ;;
    qpa) base=("${qpa_arm[@]}"); arm qpa --set reward.diagnostic_pairs=200 ;;
    # a reward trainer that trains: 200 minibatches every session, no early stop (reward.schedule =
    # "minibatches"), on both ends
    minibatches) arm minibatches --set 'reward.schedule="minibatches"' --set reward.update=200 ;;
    qpa_minibatches) base=("${qpa_arm[@]}")
      arm qpa_minibatches --set 'reward.schedule="minibatches"' --set reward.update=200 ;;
    # ties: a pair whose true returns are equal (both segments resting at the goal) answered ½ or not at
    # all, instead of B-Pref's "σ0 preferred" (teacher.ties)
    ties_equal) arm ties_equal --set 'teacher.ties="equal"' ;;
    ties_skip) arm ties_skip --set 'teacher.ties="skip"' ;;
    qpa_ties_equal) base=("${qpa_arm[@]}"); arm qpa_ties_equal --set 'teacher.ties="equal"' ;;
    *) echo "run.sh: unknown arm $a" >&2; exit 1 ;;
  esac
done
