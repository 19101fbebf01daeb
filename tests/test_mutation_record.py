"""scripts/mutation_record.py: a mutation run's verdicts kept in the repository and given back."""

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "mutation_record.py"


@pytest.fixture
def record_module(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("mutation_record", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, "MUTANTS", tmp_path / "mutants")
    monkeypatch.setattr(module, "RECORD", tmp_path / "record.json")
    return module


META = {
    "exit_code_by_key": {
        "rewardrisk.rl.gae.x_gae__mutmut_1": 1,
        "rewardrisk.rl.gae.x_gae__mutmut_2": 0,
        "rewardrisk.rl.gae.x_gae__mutmut_3": None,
        "rewardrisk.rl.gae.xǁGAEǁ__init____mutmut_1": 36,
    },
    "hash_by_function_name": {"x_gae": "0123abcd", "xǁGAEǁ__init__": "feed"},
    "type_check_error_by_key": {},
    "durations_by_key": {"rewardrisk.rl.gae.x_gae__mutmut_1": 2.5},
    "estimated_durations_by_key": {},
}


def test_a_run_saved_and_restored_gives_mutmut_its_verdicts_and_hashes_back(record_module, tmp_path):
    meta = tmp_path / "mutants" / "src" / "rewardrisk" / "rl" / "gae.py.meta"
    meta.parent.mkdir(parents=True)
    meta.write_text(json.dumps(META))
    assert record_module.save() == 0
    record = json.loads((tmp_path / "record.json").read_text())
    assert record["files"]["src/rewardrisk/rl/gae.py"] == {
        "module": "rewardrisk.rl.gae",
        "functions": {"x_gae": ["0123abcd", [1, 0, None]], "xǁGAEǁ__init__": ["feed", [36]]},
    }
    assert record_module.restore() == 2  # mutants/ holds results: nothing overwritten
    meta.unlink()
    assert record_module.restore() == 0
    restored = json.loads(meta.read_text())
    assert restored["exit_code_by_key"] == META["exit_code_by_key"]
    assert restored["hash_by_function_name"] == META["hash_by_function_name"]
    assert restored["durations_by_key"] == {}  # timings are the next run's own


def test_mutants_numbered_with_a_gap_or_no_record_are_refused(record_module, tmp_path):
    gap = dict(META, exit_code_by_key={"rewardrisk.rl.gae.x_gae__mutmut_1": 1, "rewardrisk.rl.gae.x_gae__mutmut_3": 1})
    with pytest.raises(ValueError, match=r"rewardrisk.rl.gae.x_gae: mutants not numbered 1..2"):
        record_module._compact(gap)
    assert record_module.restore() == 2  # no record
    assert record_module.save() == 2  # no results


def test_the_mutation_forkservers_preloads_never_start_jax():
    """`make mutate` forks its workers from a server that imported these modules: one that starts
    JAX's backend on import (gymnax does) would be forked mid-XLA, and every mutant would hang."""
    import subprocess
    import sys
    from pathlib import Path

    modules = (Path(__file__).parent / "mutmut_preload.txt").read_text().split()
    script = (
        "import importlib\nfrom jax._src import xla_bridge\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "    assert not xla_bridge.backends_are_initialized(), m\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
