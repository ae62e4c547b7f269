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
