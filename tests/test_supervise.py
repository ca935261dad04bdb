"""The supervising parent of a multi-process run's process (`stmax_mjx.supervise`), with stand-in
children (plain Python, no JAX) that write what JAX's C++ runtime writes when it ends a process:
absl log lines, then SIGABRT. tests/test_distributed.py::test_process_dies_mid_run[0] runs the
real case (the coordinator of a 2-process training dies)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

from stmax_mjx import supervise

ROOT = pathlib.Path(__file__).resolve().parents[1]
E_LINE = "E1221 16:32:01.123456   4242 coordination_service_agent.cc:332] Polling for error failed"
F_LINE = ("F1221 16:32:01.223456   4242 client.cc:77] Terminating process because the JAX "
          "distributed service detected fatal errors. This most likely indicates that another "
          "task died")


def _parent(child_code: str, text: bool = True) -> subprocess.CompletedProcess:
    """`supervise.run` of ``python -c child_code`` in a process of its own: its stderr and code
    (``text``: decoded with universal newlines, else bytes)."""
    code = ("import sys\nfrom stmax_mjx import supervise\n"
            f"sys.exit(supervise.run([sys.executable, '-c', {child_code!r}]))\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop(supervise.ENV, None)
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                          text=text, timeout=60)


def test_jax_abort_after_the_coordinator_died_becomes_one_line():
    """The child writes its status (process 1 of 2, checkpoint 3 of a run), a line of its own, C++
    log lines naming the distributed service, a stack trace, and aborts: the parent shows the
    child's own line, then only `coordinator_gone_line`, and exits with code 2."""
    child = textwrap.dedent(f"""
        import os, sys
        from stmax_mjx import supervise
        assert supervise.supervised()
        supervise.write_status(index=1, count=2, timeout=10.0)
        supervise.write_status(run=["/runs/a", 3])
        print("iteration 4 of 10", file=sys.stderr, flush=True)
        sys.stderr.write({E_LINE!r} + "\\n" + {F_LINE!r} + "\\n*** Check failure stack trace: ***\\n")
        sys.stderr.write("    @     0x7f0c2f0a1234  absl::log_internal::LogMessage::Die()\\n")
        sys.stderr.flush()
        os.abort()
    """)
    p = _parent(child)
    assert p.returncode == supervise.EXIT_CODE, p.stderr
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    want = supervise.coordinator_gone_line({"index": 1, "count": 2, "run": ["/runs/a", 3]})
    assert lines == ["iteration 4 of 10", want], p.stderr
    assert "process 0 (the coordinator) of 2" in want and "(1 of 2)" in want
    assert "stmax train --resume /runs/a" in want and "iteration 3" in want


def test_other_endings_pass_through_with_their_lines_and_code():
    """A C++ warning line in a run that ends with code 3: every line in order, code 3; an abort
    that names no distributed service: its lines, and 128 + SIGABRT."""
    p = _parent(f"import sys; print('a', file=sys.stderr); print({E_LINE!r}, file=sys.stderr); "
                "print('b', file=sys.stderr); sys.exit(3)")
    assert p.returncode == 3
    assert p.stderr.splitlines() == ["a", E_LINE, "b"], p.stderr
    p = _parent("import os, sys; print('E1221 16:00:00.000000 1 x.cc:1] out of memory', "
                "file=sys.stderr, flush=True); os.abort()")
    assert p.returncode == 128 + 6, p.stderr
    assert "out of memory" in p.stderr and "coordinator" not in p.stderr


def test_progress_bar_and_stdout_are_not_held():
    """A progress bar redrawn with carriage returns (no newline) reaches the terminal as written;
    stdout is the child's own."""
    p = _parent("import sys, time\nsys.stdout.write('result\\n')\n"
                "for i in range(3):\n    sys.stderr.write(f'\\rbar {i}'); sys.stderr.flush()\n"
                "sys.stderr.write('\\n')", text=False)
    assert p.returncode == 0
    assert p.stdout == b"result\n" and p.stderr == b"\rbar 0\rbar 1\rbar 2\n", p.stderr


def test_a_process_outside_a_supervised_child_writes_no_status(tmp_path, monkeypatch):
    monkeypatch.delenv(supervise.ENV, raising=False)
    supervise.write_status(index=0)  # nothing to write to: no error, no file
    assert not supervise.supervised()
    path = tmp_path / "status.json"
    monkeypatch.setenv(supervise.ENV, str(path))
    supervise.write_status(index=1, count=2)
    supervise.write_status(run=["/r", None])
    assert supervise.supervised() and path.read_text() == '{"index": 1, "count": 2, "run": ["/r", null]}'
