"""Keep a mutation run's verdicts in the repository, so that a fresh clone goes on with it.

    .venv/bin/python scripts/mutation_record.py save      # mutants/ -> tests/mutation_record.json
    .venv/bin/python scripts/mutation_record.py restore   # tests/mutation_record.json -> mutants/

A full `make mutate` takes hours on 2 cores. mutmut keeps its verdicts in `mutants/`
(git-ignored): one `.meta` file per mutated source file, with each mutant's exit code and a
hash of each function's source. `save` writes the verdicts and hashes to the record;
`restore` writes them back as those `.meta` files in a clone that has no `mutants/` yet.
`mutmut run` (`make mutate-continue`) then regenerates the mutants, keeps the verdicts of
every function whose hash is unchanged (mutmut's own rule when a source file changes), and
tests the rest: the mutants of changed or new functions and those the run did not reach.
`make mutate` starts afresh and is the authority.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORD = ROOT / "tests" / "mutation_record.json"
MUTANTS = ROOT / "mutants"
FORMAT = 1


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _meta_files() -> list[Path]:
    return sorted(MUTANTS.joinpath("src").rglob("*.py.meta"))


def _read_meta(meta: Path) -> dict:
    """A `.meta` file, read again while a running mutmut is rewriting it (it writes in place)."""
    for _ in range(19):
        try:
            return json.loads(meta.read_text())
        except json.JSONDecodeError:
            time.sleep(0.1)
    return json.loads(meta.read_text())


def _compact(data: dict) -> dict:
    """One file's verdicts as {"module", "functions": {name: [hash, codes of mutants 1..n]}}:
    mutmut names mutant i of function f `module.f__mutmut_i`, numbered from 1."""
    module, functions = None, {}
    for key, code in data["exit_code_by_key"].items():
        prefix, _, number = key.rpartition("__mutmut_")
        module_name, _, function = prefix.rpartition(".")
        module = module or module_name
        if module_name != module:
            raise ValueError(f"{key}: another module than {module}")
        functions.setdefault(function, {})[int(number)] = code
    compact: dict = {"module": module, "functions": {}}
    for function, codes in sorted(functions.items()):
        if sorted(codes) != list(range(1, len(codes) + 1)):
            raise ValueError(f"{module}.{function}: mutants not numbered 1..{len(codes)}")
        compact["functions"][function] = [
            data["hash_by_function_name"].get(function),
            [codes[i + 1] for i in range(len(codes))],
        ]
    return compact


def _expand(compact: dict) -> tuple[dict, dict]:
    """(hash by function, exit code by mutant name) of `_compact`'s form."""
    hashes, codes = {}, {}
    for function, (digest, verdicts) in compact["functions"].items():
        if digest is not None:
            hashes[function] = digest
        for i, code in enumerate(verdicts):
            codes[f"{compact['module']}.{function}__mutmut_{i + 1}"] = code
    return hashes, codes


def _text(record: dict) -> str:
    """The record as JSON with one function a line, so that a new run's diff shows what changed."""
    dump = lambda value: json.dumps(value, ensure_ascii=False, separators=(",", ":"))  # noqa: E731
    files = []
    for path, data in record["files"].items():
        functions = ",\n".join(f"   {dump(name)}: {dump(entry)}" for name, entry in data["functions"].items())
        files.append(f'  {dump(path)}: {{"module": {dump(data["module"])}, "functions": {{\n{functions}\n  }}}}')
    head = f'{{"format": {record["format"]}, "source_commit": {dump(record["source_commit"])}, "files": {{\n'
    return head + ",\n".join(files) + "\n}}\n"


def save() -> int:
    metas = _meta_files()
    if not metas:
        print("no mutation results: run `make mutate` first", file=sys.stderr)
        return 2
    files = {}
    for meta in metas:
        data = _read_meta(meta)
        if data["exit_code_by_key"]:
            files[str(meta.relative_to(MUTANTS).with_suffix(""))] = _compact(data)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    if subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "src"], cwd=ROOT).returncode:
        commit += "+uncommitted"  # the verdicts are of a source tree that commit does not hold
    record = {"format": FORMAT, "source_commit": commit, "files": files}
    temporary = RECORD.with_suffix(".json.tmp")
    temporary.write_text(_text(record))
    temporary.replace(RECORD)
    codes = [c for f in files.values() for _, verdicts in f["functions"].values() for c in verdicts]
    print(f"{_shown(RECORD)}: {len(codes)} mutants, {sum(c is not None for c in codes)} with a verdict")
    return 0


def restore() -> int:
    if not RECORD.exists():
        print(f"no record: {_shown(RECORD)} is missing", file=sys.stderr)
        return 2
    if _meta_files():
        print("mutants/ holds results already: `mutmut run` goes on with them", file=sys.stderr)
        return 2
    record = json.loads(RECORD.read_text())
    if record.get("format") != FORMAT:
        print(f"{RECORD.name}: format {record.get('format')!r}, this script reads {FORMAT}", file=sys.stderr)
        return 2
    for name, data in record["files"].items():
        meta = MUTANTS / f"{name}.meta"
        meta.parent.mkdir(parents=True, exist_ok=True)
        hashes, codes = _expand(data)
        meta.write_text(
            json.dumps(
                {
                    "exit_code_by_key": codes,
                    "hash_by_function_name": hashes,
                    "type_check_error_by_key": {},
                    "durations_by_key": {},
                    "estimated_durations_by_key": {},
                },
                indent=4,
            )
        )
    print(f"mutants/: the verdicts of {len(record['files'])} files, saved at {record['source_commit']}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=["save", "restore"])
    return save() if parser.parse_args().action == "save" else restore()


if __name__ == "__main__":
    sys.exit(main())
