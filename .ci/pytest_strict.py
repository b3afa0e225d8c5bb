"""Run the whole pytest suite and map its exit codes deliberately.

pytest exit codes: 0 all passed, 1 some failed, 2 interrupted, 3 internal error,
4 usage error, 5 no tests collected. Only 0 is success: in particular 5 (zero
tests) must fail CI, because a suite that collects nothing proves nothing.
"""

from __future__ import annotations

import sys

import pytest

MEANING = {
    0: "all tests passed",
    1: "some tests failed",
    2: "the test run was interrupted",
    3: "pytest hit an internal error",
    4: "pytest was called wrongly (usage error)",
    5: "no tests were collected: refusing to pass on an empty suite",
}


def main() -> int:
    code = int(pytest.main(sys.argv[1:]))
    print(f"pytest exit code {code}: {MEANING.get(code, 'unknown exit code')}", file=sys.stderr)
    return 0 if code == 0 else (code or 1)


if __name__ == "__main__":
    sys.exit(main())
