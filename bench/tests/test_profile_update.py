"""bench/profile_update.py's arithmetic (the profiling itself needs CUPTI on a GPU): per-unit kernels from two
traces, and the iteration row's step time read from `qpa bench --out`."""

import importlib.util
import os

spec = importlib.util.spec_from_file_location("profile_update", os.path.join(os.path.dirname(__file__), "..", "profile_update.py"))
profile_update = importlib.util.module_from_spec(spec)
spec.loader.exec_module(profile_update)

ITERATION_MD = """# qpa bench on NVIDIA H100 80GB HBM3

| training iteration | matmul | runs × envs | warm-up run to step 1010 s | first session s | per step ms (all runs) | steady split |
|---|---|---:|---:|---:|---:|---|
| walker_walk qpa (configs/walker_walk_qpa.toml) | tf32 | 15 × 1 | 48.9 | 4.2 | 10.56 | env 18 %, act 23 % |

| workload | matmul | R | first call s | ms per call | run-updates/s |
|---|---|---:|---:|---:|---:|
| SAC update (obs 24, act 6, 1024x2, batch 1024) | tf32 | 15 | 0.1 | 5.93 | 2531 |
"""


def test_kernels_per_unit_are_the_difference_of_two_traces_over_the_units_between_them():
    small = {"gemm": [10, 100.0], "setup": [5, 50.0]}
    large = {"gemm": [30, 300.0], "setup": [5, 50.0], "late": [2, 4.0]}
    rows, total, launches = profile_update.per_unit(small, large, 20)
    # the set-up both traces share cancels; a kernel only the longer trace has counts in full
    assert rows == [("gemm", 1.0, 10.0), ("late", 0.1, 0.2)]
    assert (total, launches) == (10.2, 1.1)


def test_the_step_time_is_read_from_the_iteration_row_not_the_sac_rows(tmp_path):
    md = tmp_path / "iteration.md"
    md.write_text(ITERATION_MD)
    assert profile_update.iteration_step_ms(str(md)) == 10.56


def test_the_iteration_call_names_the_config_its_overrides_and_the_steps():
    args = profile_update.iteration_args("tf32", 300, "configs/walker_walk_qpa.toml", ["run.seed_steps=500"], "/tmp/x.md")
    i = args.index("--iteration")
    assert args[i + 1] == "configs/walker_walk_qpa.toml"
    assert args[args.index("--iteration-steps") + 1] == "300"
    assert args[args.index("--iteration-set") + 1] == "run.seed_steps=500"
    assert args[args.index("--precision") + 1] == "tf32" and args[args.index("--out") + 1] == "/tmp/x.md"


def test_the_timeline_is_the_window_before_the_host_traces_last_step(tmp_path):
    import csv

    host = tmp_path / "t.host.csv"
    # the last step's store ends at 3 s; the final evaluation after it is no step
    host.write_text("part,start_ns,end_ns\nact,1000000000,1100000000\nstore,1900000000,2000000000\nstore,2900000000,3000000000\neval,3000000000,9000000000\n")
    end = profile_update.last_step_end(str(host))
    assert end == 3e9
    # a trace's `ts` is µs after its base (1 s here): kernels at 2.5, 2.9 and 3.5 s, a driver call at 2.95 s, a
    # host op the timeline leaves out
    events = [
        {"ph": "X", "cat": "kernel", "name": "early", "ts": 1.5e6, "dur": 10.0, "args": {"stream": 7}},
        {"ph": "X", "cat": "kernel", "name": "gemm", "ts": 1.9e6, "dur": 20.0, "args": {"stream": 7}},
        {"ph": "X", "cat": "cuda_driver", "name": "cuLaunchKernel", "ts": 1.95e6, "dur": 5.0, "tid": 42},
        {"ph": "X", "cat": "cpu_op", "name": "aten::mm", "ts": 1.96e6, "dur": 5.0},
        {"ph": "X", "cat": "kernel", "name": "after", "ts": 2.5e6, "dur": 10.0, "args": {"stream": 7}},
    ]
    out = tmp_path / "t.device.csv"
    profile_update.write_timeline(str(out), events, 1e9, 200.0, end)
    rows = list(csv.DictReader(open(out)))
    assert [r["name"] for r in rows] == ["gemm", "cuLaunchKernel"]
    assert (rows[0]["start_ns"], rows[0]["end_ns"], rows[0]["where"]) == ("2900000000", "2900020000", "7")
    assert rows[1]["where"] == "42"


def test_the_reward_profile_times_the_reward_rows_alone():
    args = profile_update.reward_args(15, 25)
    assert "--no-sac" in args and args[args.index("--runs") + 1] == "15" and args[args.index("--iters") + 1] == "25"
    assert args[args.index("--precision") + 1] == "f32"
