"""Two stages side by side (``torchrl_a2.pipeline.beside``): results, errors, and no orphan left."""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from torchrl_a2.errors import StageMismatch
from torchrl_a2.pipeline import beside
from torchrl_a2.pipeline.beside import can_run_beside, run_beside

pytestmark = pytest.mark.skipif(not can_run_beside(), reason="stages run side by side only on Linux")


def test_the_second_call_runs_in_a_process_of_its_own():
    here, there = run_beside(os.getpid, os.getpid, jobs=2)
    assert here == os.getpid() and there != here
    assert run_beside(os.getpid, os.getpid, jobs=1) == (os.getpid(), os.getpid())


def test_an_error_in_the_child_is_raised_here_with_its_type():
    def there():
        raise StageMismatch("stage 'extract' was run with other inputs")

    with pytest.raises(StageMismatch, match="other inputs"):
        run_beside(lambda: None, there, jobs=2)


def test_a_child_that_dies_without_a_result_is_named():
    with pytest.raises(RuntimeError, match=r"the 'extract' stage ran in a process of its own that ended without a "
                                           r"result \(exit code -9\)"):
        run_beside(lambda: None, lambda: os.kill(os.getpid(), signal.SIGKILL), jobs=2, name="the 'extract' stage")


def test_an_error_here_kills_the_child_at_once(tmp_path):
    marker = tmp_path / "late"

    def there():
        time.sleep(30)
        marker.write_text("written after its parent gave up")

    def here():
        raise ValueError("bad config")

    t = time.perf_counter()
    with pytest.raises(ValueError, match="bad config"):
        run_beside(here, there, jobs=2)
    assert time.perf_counter() - t < 10 and not marker.exists()


def test_the_child_dies_with_a_killed_parent(tmp_path):
    """SIGKILL to the pipeline's process leaves no child writing into the run directory."""
    pid_file = tmp_path / "child.pid"
    script = textwrap.dedent(f"""
        import importlib.util, os, time
        from pathlib import Path

        # the module alone, without the package's imports (torch): the test waits less
        spec = importlib.util.spec_from_file_location("beside", {str(Path(beside.__file__))!r})
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        run_beside = module.run_beside

        def there():
            Path({str(pid_file)!r}).write_text(str(os.getpid()))
            time.sleep(60)

        run_beside(lambda: time.sleep(60), there, jobs=2)
    """)
    parent = subprocess.Popen([sys.executable, "-c", script])
    try:
        for _ in range(300):
            if pid_file.exists() and pid_file.read_text():
                break
            time.sleep(0.05)
        child = int(pid_file.read_text())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        for _ in range(100):
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            os.kill(child, signal.SIGKILL)
            pytest.fail("the child outlived its killed parent")
    finally:
        parent.kill()


def test_not_forked_while_another_thread_holds_tqdms_lock():
    """tqdm's monitor thread takes its lock now and then: a child forked meanwhile would hang at its
    first bar. The fork waits for the lock instead."""
    script = textwrap.dedent(f"""
        import importlib.util, threading, time
        from tqdm.auto import tqdm  # the package's bars: a subclass holding a lock of its own

        spec = importlib.util.spec_from_file_location("beside", {str(Path(beside.__file__))!r})
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        for _ in tqdm(range(2)):  # tqdm's lock made and its monitor thread started, as a stage's bars leave them
            pass
        held = threading.Event()

        def hold():
            with tqdm.get_lock():
                held.set()
                time.sleep(0.5)
        threading.Thread(target=hold).start()
        held.wait()
        print(module.run_beside(lambda: 1, lambda: sum(tqdm(range(3), disable=False)), jobs=2))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=20)
    assert done.returncode == 0 and done.stdout.strip() == "(1, 3)", done.stderr


@pytest.mark.parametrize("jobs", [0, -1, 1.5, True, "2"])
def test_run_pipeline_refuses_a_bad_jobs_before_writing_anything(tmp_path, jobs):
    from torchrl_a2.pipeline import run_pipeline

    with pytest.raises(ValueError, match=r"jobs must be None .* or an int >= 1, got"):
        run_pipeline(tmp_path / "run", jobs=jobs)
    assert not (tmp_path / "run").exists()
