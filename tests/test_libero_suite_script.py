"""scripts/libero_suite.sh, the hours-long run of a LIBERO suite, with a stand-in ``roboflow4d`` that logs each
command and writes what the real one would: the order of its steps, what it ships, what a re-run skips, and
COLLECT_ONLY."""

import os
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[1] / "scripts" / "libero_suite.sh"
STAND_IN = r"""#!/usr/bin/env bash
# logs its command; makes what the real command's later steps read
echo "$*" >> "$LOG"
out=""; prev=""
for a in "$@"; do [[ $prev == --out ]] && out=$a; prev=$a; done
case $1 in
  collect) mkdir -p "$out"; echo '{"kept": [0]}' > "$out/collect.json" ;;
  make-flows) touch "$out" ;;
  train-flow|train-policy) mkdir -p "$out/model"; echo '{}' > "$out/train_config.json"; : > "$out/metrics.jsonl" ;;
  eval-suite) mkdir -p "$out"; echo '{}' > "$out/suite.json" ;;
esac
"""


@pytest.fixture
def stand_in(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "roboflow4d").write_text(STAND_IN)
    (bin_dir / "python").write_text('#!/usr/bin/env bash\necho "python $*" >> "$LOG"\n')
    for tool in ("roboflow4d", "python"):
        (bin_dir / tool).chmod(0o755)
    return bin_dir


def _run(tmp_path, stand_in, **env) -> list[str]:
    log = tmp_path / "log"
    log.unlink(missing_ok=True)
    env = {**os.environ, "BIN": str(stand_in), "LOG": str(log), "TASKS": "0 1", "DATA": str(tmp_path / "data"),
           "RUNS": str(tmp_path / "runs"), "CHECKPOINTS": str(tmp_path / "ckpt"), "RECORDS": str(tmp_path / "rec"),
           **env}
    subprocess.run(["bash", str(SCRIPT), "libero_object"], check=True, env=env, capture_output=True, text=True)
    return [line.split()[0] for line in log.read_text().splitlines()]


def test_a_suite_collects_trains_ships_then_evaluates_both_arms_and_a_rerun_only_evaluates(tmp_path, stand_in):
    steps = _run(tmp_path, stand_in)
    assert steps == ["collect", "collect", "make-flows", "train-flow", "train-policy", "train-policy", "eval-suite",
                     "eval-suite", "python"]
    for task in (0, 1):  # each task's collect record beside the suite's records
        assert (tmp_path / "rec" / "libero_object" / "collect" / f"task_{task}.json").read_text() == '{"kept": [0]}\n'
    for arm in ("world", "dp", "dp-plans"):  # shipped with their training configs and logs
        assert (tmp_path / "ckpt" / f"libero_object-{arm}" / "train_config.json").is_file()
    log = (tmp_path / "log").read_text().splitlines()
    assert "--policy " + str(tmp_path / "ckpt" / "libero_object-dp-plans") in log[7]
    assert "--planner " + str(tmp_path / "ckpt" / "libero_object-world") in log[7]
    assert _run(tmp_path, stand_in) == ["eval-suite", "eval-suite", "python"]  # evaluations resume from the shipped


def test_collect_only_stops_after_the_demos(tmp_path, stand_in):
    assert _run(tmp_path, stand_in, COLLECT_ONLY="1") == ["collect", "collect"]
