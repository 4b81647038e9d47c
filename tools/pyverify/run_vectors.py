#!/usr/bin/env python3
"""Run eds_verify.py on every golden vector in tests/vectors and compare with case.json.

For each case: exit status, and the failure's reason code, record index and sequence, must
equal the expectation. Prints one line per case, then `N passed, M failed`. Exit status: 0 if
every case passed, 1 if any failed (or none was found), 2 if the `blake3`
module is missing.
"""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
VERIFIER = HERE / "eds_verify.py"
VECTORS = HERE / ".." / ".." / "tests" / "vectors"
TIMEOUT_SECONDS = 120
# The modules eds_verify.py imports from outside the standard library.
REQUIRED_MODULES = ("blake3",)


@dataclass(frozen=True)
class Outcome:
    exit: int
    code: str | None
    index: int | None
    sequence: int | None

    def describe(self) -> str:
        return f"exit={self.exit} code={self.code} index={self.index} sequence={self.sequence}"


def expected_outcome(case: dict) -> Outcome:
    return Outcome(case["exit"], case.get("code"), case.get("index"), case.get("sequence"))


def verifier_command(case_dir: Path, case: dict) -> list[str]:
    command = [sys.executable, str(VERIFIER), str(case_dir / "bundle"), "--json"]
    for pubkey in case.get("pubkeys", []):
        command += ["--pubkey", pubkey]
    if case.get("trusted_keys_file"):
        command += ["--trusted-keys", str(case_dir / "trusted-keys.txt")]
    for name in case.get("checkpoints", []):
        command += ["--checkpoint", str(case_dir / name)]
    for witness in case.get("witness_keys", []):
        command += ["--witness-key", witness]
    return command


def run_case(case_dir: Path, case: dict) -> tuple[Outcome | None, str]:
    """The verifier's outcome, or None and a reason if its output could not be understood."""
    try:
        proc = subprocess.run(verifier_command(case_dir, case), capture_output=True, text=True,
                              timeout=TIMEOUT_SECONDS)
    except subprocess.TimeoutExpired:
        return None, f"no verdict within {TIMEOUT_SECONDS} s"
    try:
        report = json.loads(proc.stdout)
        failure = report.get("failure") or {}
    except (json.JSONDecodeError, AttributeError):
        return None, f"exit={proc.returncode}, no JSON object; stderr: {proc.stderr.strip()}"
    return Outcome(proc.returncode, failure.get("code"), failure.get("index"),
                   failure.get("sequence")), ""


def missing_modules() -> list[str]:
    missing = []
    for name in REQUIRED_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name.split(".")[0])
    return missing


def check_case(case_dir: Path) -> tuple[bool, str]:
    """(passed, the line to print) for one case directory."""
    try:
        case = json.loads((case_dir / "case.json").read_text(encoding="utf-8"))
        expected = expected_outcome(case)
    except (OSError, ValueError, KeyError, TypeError) as e:
        return False, f"FAIL {case_dir.name}: unreadable case.json ({e})"
    actual, problem = run_case(case_dir, case)
    if actual == expected:
        return True, f"PASS {case_dir.name}: {actual.describe()}"
    got = actual.describe() if actual else problem
    return False, f"FAIL {case_dir.name}: expected {expected.describe()}; got {got}"


def main() -> int:
    missing = missing_modules()
    if missing:
        print(f"run_vectors: missing Python module(s) {', '.join(missing)} needed by "
              f"eds_verify.py; run: {sys.executable} -m pip install blake3",
              file=sys.stderr)
        return 2
    case_dirs = sorted(p for p in VECTORS.resolve().iterdir() if (p / "case.json").is_file()) \
        if VECTORS.is_dir() else []
    passed = failed = 0
    for case_dir in case_dirs:
        ok, line = check_case(case_dir)
        print(line)
        if ok:
            passed += 1
        else:
            failed += 1
    print(f"{passed} passed, {failed} failed")
    return 0 if failed == 0 and passed > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
