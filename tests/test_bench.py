"""The benchmarks run and end with one JSON line holding the figures the issues track."""
import json
import subprocess
import sys

import pytest


@pytest.mark.slow
@pytest.mark.parametrize("suite,keys", [
    ("sim", ["particle_substeps_per_s", "seconds_per_env_step", "profile_5k"]),
    ("render", ["render_ms_128", "fluid_frame_ms_640x480"]),
    ("tasks", ["scoopball_4d_episode_s", "scoopball_6d_episode_s", "pourwater_3d_episode_s"]),
    ("tfn", ["train_step_s_2000", "infer_ms_2000", "serve_roundtrip_ms_2000", "serve_overhead_ms_2000",
             "serve_transport_ms_2000"]),
    ("overlap", ["overlap_train_step_s", "overlap_train_step_beside_s", "overlap_episodes_s",
                 "overlap_episodes_beside_s", "overlap_gain"]),
])
def test_bench_suite_ends_with_json(suite, keys):
    extra = ["--no-compile"] if suite == "sim" else []
    out = subprocess.run([sys.executable, "-m", "tools.bench", suite, "--quick", "--json", *extra],
                         capture_output=True, text=True, timeout=900, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for key in keys:
        assert key in result
    for key, value in result.items():
        if isinstance(value, float) and "overhead" not in key:    # a difference of two timings may be < 0
            assert value > 0, key


@pytest.mark.parametrize("item,reason", [("bogus=1", "unknown config key 'SimConfig.bogus'"),
                                         ("warm_start=3", "must lie in [0, 1]"),
                                         ("warm_start", "must look like key=value"),
                                         ("solver=wcsph", "set substeps >= 28")])
def test_bench_sim_refuses_a_bad_override_before_timing(item, reason, capsys):
    from tools.bench import main

    with pytest.raises(SystemExit) as exit_info:
        main(["sim", "--set", item])
    assert exit_info.value.code == 2
    assert reason in capsys.readouterr().err


@pytest.mark.slow
def test_bench_sim_times_overrides_against_the_defaults_in_one_run():
    out = subprocess.run([sys.executable, "-m", "tools.bench", "sim", "--quick", "--json", "--no-compile",
                          "--set", "warm_start=0.5", "--set", "iterations=8"],
                         capture_output=True, text=True, timeout=900, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["overrides"] == {"warm_start": 0.5, "iterations": 8}
    for k in ("2k", "5k", "10k"):
        ratio = result[f"overrides_time_ratio_{k}"]
        assert ratio == pytest.approx(result[f"seconds_per_env_step_{k}_overrides"] / result[f"seconds_per_env_step_{k}"])
    # twice the solver iterations cost more than the defaults at 10k particles, whatever the noise
    assert result["overrides_time_ratio_10k"] > 1.2
