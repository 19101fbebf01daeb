"""Print the mutation score of the last `mutmut run` (`make mutate`).

Reads mutmut's results (`mutmut export-cicd-stats`, `mutmut results`) and the
mutants judged equivalent in tests/equivalent_mutants.txt (one name per line,
`#` starts a comment saying why; docs/mutation.md explains each). Prints the
counts, the surviving mutants that are not on that list, and

    score = killed / (killed + survived), equivalent survivors left out,

where a timeout counts as killed and "no tests" (a mutant no selected test
reaches) counts in neither. Exits 1 when a listed equivalent mutant no longer
exists or was killed: the list must be reviewed after a change of the code.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUTMUT = Path(sys.executable).with_name("mutmut")


def equivalent_mutants() -> dict[str, str]:
    out = {}
    for line in (ROOT / "tests" / "equivalent_mutants.txt").read_text().splitlines():
        name, _, why = line.partition("#")
        if name.strip():
            out[name.strip()] = why.strip()
    return out


def mutmut(*args: str) -> str:
    return subprocess.run([str(MUTMUT), *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout


def main() -> int:
    if not (ROOT / "mutants").is_dir():
        print("no mutation results: run `make mutate` first", file=sys.stderr)
        return 2
    mutmut("export-cicd-stats")
    stats = json.loads((ROOT / "mutants" / "mutmut-cicd-stats.json").read_text())
    status = {}
    for line in mutmut("results", "--all", "true").splitlines():
        name, _, state = line.strip().rpartition(": ")
        if name:
            status[name] = state
    equivalent = equivalent_mutants()
    survivors = sorted(n for n, s in status.items() if s == "survived")
    judged = [n for n in survivors if n in equivalent]
    stale = sorted(n for n in equivalent if status.get(n) != "survived")
    killed = stats["killed"] + stats["timeout"]
    survived = stats["survived"] + stats["suspicious"] + stats["segfault"] - len(judged)
    not_checked = sum(1 for s in status.values() if s == "not checked")
    print(
        f"mutants: {stats['total']}  killed: {stats['killed']}  timeout: {stats['timeout']}  "
        f"survived: {stats['survived']} ({len(judged)} judged equivalent)  suspicious: {stats['suspicious']}  "
        f"no tests: {stats['no_tests']}  skipped: {stats['skipped']}  not checked: {not_checked}"
    )
    print(f"mutation score: {killed} / {killed + survived} = {killed / max(killed + survived, 1):.1%}")
    for name in survivors:
        if name not in equivalent:
            print(f"  survived: {name}")
    for name in stale:
        print(f"  listed as equivalent but {status.get(name, 'absent')}: {name}", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
