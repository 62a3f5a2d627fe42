"""The tally both output checkers share: `check(name, cond, detail)` prints
ok/FAIL lines, `finish()` prints the totals and exits non-zero on a failure."""
import sys

_passed = _failed = 0


def check(name, cond, detail=""):
    global _passed, _failed
    if cond:
        _passed += 1
        print(f"ok   {name}")
    else:
        _failed += 1
        print(f"FAIL {name} {detail}")


def finish():
    print(f"{_passed} passed, {_failed} failed")
    sys.exit(1 if _failed else 0)
