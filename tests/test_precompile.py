"""`benchmarks/_common.Precompiler`: children in order, their JSON, failures reported, not raised."""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))

from _common import Precompiler  # noqa: E402


def test_precompiler_returns_each_childs_json_or_its_error():
    ok = [sys.executable, "-c", "import json; print('noise'); print(json.dumps({'compile_s': {'f': 1.5}}))"]
    bad = [sys.executable, "-c", "import sys; sys.stderr.write('boom\\n'); sys.exit(3)"]
    pre = Precompiler([ok, bad, ok], workers=2)
    try:
        first, failed, last = pre.wait(0), pre.wait(1), pre.wait(2)
    finally:
        pre.close()
    assert first["compile_s"] == {"f": 1.5} and first["precompile_wall_s"] > 0
    assert last["compile_s"] == {"f": 1.5}
    assert "error" in failed and "exited 3" in failed["error"] and "boom" in failed["error"]
