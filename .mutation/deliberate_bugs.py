"""The deliberate one-line bugs of issue 13, each applied alone to a scratch copy of the repository,
against the given test files (default: the whole suite). Prints which tests fail for each.

    .venv/bin/python .mutation/deliberate_bugs.py tests/test_thesis_claims.py \
        tests/test_plant_records.py tests/test_mpc_rejects_contact.py

A bug whose target line is no longer in the code (the module was rewritten) is reported as
"not applicable" instead of being applied. Not part of CI.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: name -> (file, original text, buggy text)
BUGS = {
    "feasibility verdict over the min of T1bar + T2bar": (
        "src/npd_mpc/feasibility.py",
        "return max((r.T1_bar + r.T2_bar for r in self.robots), default=0.0)",
        "return min((r.T1_bar + r.T2_bar for r in self.robots), default=0.0)"),
    "reconfiguration gain gamma halved": (
        "src/npd_mpc/strategies/reconfiguration.py",
        "u[2 + i] = self.gamma * err",
        "u[2 + i] = 0.5 * self.gamma * err"),
    "MPC accepts a plan whose slack exceeds max_violation": (
        "src/npd_mpc/mpc/controller.py",
        "ok = res.ok and res.slack <= s.max_violation",
        "ok = res.ok"),
    "compiled grasp error recorded one step late": (
        "src/npd_mpc/simulate.py",
        "[qn, ca.norm_2(sym.grasp_map(qn) - hd), sym.arm_body(qn)[0, :].T]",
        "[qn, ca.norm_2(sym.grasp_map(q) - hd), sym.arm_body(qn)[0, :].T]"),
    "compiled grasp error x 0": (
        "src/npd_mpc/simulate.py",
        "[qn, ca.norm_2(sym.grasp_map(qn) - hd), sym.arm_body(qn)[0, :].T]",
        "[qn, 0 * ca.norm_2(sym.grasp_map(qn) - hd), sym.arm_body(qn)[0, :].T]"),
}


def main(tests: list[str]) -> int:
    with tempfile.TemporaryDirectory(prefix="npd-bugs-") as tmp:
        scratch = Path(tmp)
        tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                                 check=True).stdout.splitlines()
        for rel in tracked:  # the working tree's version of every tracked file
            src = ROOT / rel
            if src.is_file():
                (scratch / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, scratch / rel)
        env = {**os.environ, "PYTHONPATH": f"{scratch / 'src'}{os.pathsep}{scratch}"}
        for name, (rel, old, new) in BUGS.items():
            path = scratch / rel
            text = path.read_text()
            if text.count(old) != 1:
                print(f"## {name}: not applicable (target line not found in {rel})")
                continue
            path.write_text(text.replace(old, new))
            try:
                r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                                    *(tests or ["tests"])], cwd=scratch, env=env,
                                   capture_output=True, text=True)
            finally:
                path.write_text(text)
            failed = [ln.split(" - ")[0].removeprefix("FAILED ")
                      for ln in r.stdout.splitlines() if ln.startswith("FAILED")]
            print(f"## {name}: {'CAUGHT' if failed else 'NOT CAUGHT'} "
                  f"({r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.returncode})")
            for f in failed:
                print(f"    {f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
