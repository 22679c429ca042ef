"""CI guard: fails unless the pytest JUnit report shows tests ran, none failed, errored or was skipped, and
every required test module contributed. Keeps "no tests collected" or a silently skipped suite from passing.

    python check_junit.py REPORT.xml test_layout test_roundtrip ...
"""

import sys
import xml.etree.ElementTree as ET


def main() -> int:
    path, required = sys.argv[1], sys.argv[2:]
    root = ET.parse(path).getroot()
    cases = list(root.iter("testcase"))
    bad = [c for c in cases if any(c.find(t) is not None for t in ("failure", "error", "skipped"))]
    modules = {c.get("classname", "").split(".")[-1] for c in cases}
    missing = [m for m in required if m not in modules]
    print(f"check_junit: {len(cases)} tests, {len(bad)} failed/errored/skipped, modules {sorted(modules)}")
    if not cases or bad or missing:
        print(f"check_junit: FAIL (missing modules: {missing}; bad: {[c.get('name') for c in bad]})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
