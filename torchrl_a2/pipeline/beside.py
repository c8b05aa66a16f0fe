"""Two independent stages at once: one in this process, the other in a forked child that dies with it.

The pipeline's stages that read only what earlier stages wrote (``quantize`` and ``machine_net``,
``evaluate`` and ``extract``) need not wait for each other: on two cores they run side by side.
The child is forked (it inherits the loaded modules, so nothing is imported again) and asks the
kernel to kill it when its parent ends, however the parent ends (``prctl(PR_SET_PDEATHSIG)``,
Linux only): a killed run leaves no orphan writing into its directory, so the run's lock can end
with the parent alone (the pipeline's child closes its copy). Each stage seeds its own generators, so its outputs
are the same bit for bit whichever process runs it.

Examples:
    >>> run_beside(lambda: 1, lambda: 2, jobs=1)  # one job: one after the other, here
    (1, 2)
"""
from __future__ import annotations

import codecs
import io
import os
import pickle
import signal
import sys
import threading
import traceback
import warnings

__all__ = ["can_run_beside", "default_jobs", "run_beside", "runs_beside"]


def default_jobs() -> int:
    """The stages run at once by default: 2 where this process may use 2 cores or more, else 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return 2 if cores >= 2 else 1


def can_run_beside(device=None) -> bool:
    """Whether a child can be forked safely here: Linux (the kill-with-parent guarantee), the CPU (a
    forked process cannot use CUDA that its parent initialised)."""
    return sys.platform.startswith("linux") and str(device or "cpu").startswith("cpu")


def runs_beside(jobs: int | None = None, device=None) -> bool:
    """Whether :func:`run_beside` with these ``jobs`` and ``device`` runs its two calls at once."""
    return (default_jobs() if jobs is None else jobs) >= 2 and can_run_beside(device)


def _die_with_parent(parent: int) -> None:
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(1, signal.SIGKILL, 0, 0, 0) != 0:  # 1: PR_SET_PDEATHSIG
        os._exit(70)
    if os.getppid() != parent:  # the parent ended before the request took hold
        os._exit(70)


def _write_to(fd: int):
    return io.TextIOWrapper(io.FileIO(fd, "w"), encoding="utf-8", errors="replace", line_buffering=True,
                            write_through=True)


def _relay(fd: int, stream) -> None:
    """Copies what the child prints into ``stream``, this process's own (a notebook's or a test's
    capture, which a forked child's writes would never reach)."""
    decode = codecs.getincrementaldecoder("utf-8")(errors="replace")
    with io.FileIO(fd, "r") as pipe:
        while chunk := pipe.read(4096):
            try:
                stream.write(decode.decode(chunk))
                stream.flush()
            except (OSError, ValueError):  # the stream closed: keep draining so the child never blocks
                pass


def _own_tqdm_locks() -> None:
    """Fresh tqdm locks in the child, for tqdm's class and each subclass holding its own
    (``tqdm.auto``'s): tqdm's monitor thread may have held one at the fork, and no thread of the
    child would ever release it (its first bar would hang); nor does the child share tqdm's
    cross-process lock, which a child killed mid-refresh would leave taken for the parent."""
    from tqdm import std

    classes = [std.tqdm]
    while classes:
        cls = classes.pop()
        classes += cls.__subclasses__()
        if cls is std.tqdm or "_lock" in vars(cls):
            cls.set_lock(threading.RLock())


def _child(there, pipe, parent: int, out: int, err: int, unused: tuple) -> None:
    _die_with_parent(parent)
    for fd in unused:
        os.close(fd)
    sys.stdout, sys.stderr = _write_to(out), _write_to(err)
    _own_tqdm_locks()
    try:
        message = ("ok", there())
    except BaseException as err:  # noqa: BLE001 - handed to the parent, which raises it
        message = ("error", err, traceback.format_exc())
    try:
        data = pickle.dumps(message)
        pickle.loads(data)  # an exception that does not unpickle is sent as its text
    except Exception:  # noqa: BLE001
        text = message[2] if message[0] == "error" else f"an unpicklable result {type(message[1]).__name__}"
        data = pickle.dumps(("error", RuntimeError(text), text))
    pipe.send_bytes(data)
    pipe.close()


def _end(child, answered: bool, fds, connections, relays) -> None:
    """Reaps ``child`` (killed first unless it ``answered``: an error or interrupt here means its
    work is not wanted) and closes what is left open; the relays close their own pipes."""
    if child is not None and child.pid is not None:
        if not answered:
            child.kill()
        child.join()
        child.close()
    for fd in fds:
        if fd is not None:
            os.close(fd)
    for connection in connections:
        connection.close()
    for relay in relays:
        relay.join(timeout=5)  # the pipes end with the child (a grandchild holding one is not waited for)


def run_beside(here, there, jobs: int | None = None, device=None, name: str = "the stage"):
    """``(here(), there())``, ``there`` run in a forked child while ``here`` runs in this process.

    Args:
        here, there: callables of no argument; ``there``'s result must pickle.
        jobs: 1 runs them one after the other here; default :func:`default_jobs`.
        device: the stages' device; anything but the CPU runs them one after the other.
        name: what ``there`` is, for the error raised when its process ends without a result.

    An error in either is raised here (the child's with its own type where it pickles); an error
    or interrupt here kills the child first.
    """
    if not runs_beside(jobs, device):
        return here(), there()
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)
    (out_r, out_w), (err_r, err_w) = os.pipe(), os.pipe()
    child, relays, answered = None, [], False
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        child = ctx.Process(target=_child, args=(there, send, os.getpid(), out_w, err_w, (out_r, err_r)), daemon=True)
        with warnings.catch_warnings():  # 3.12+ warns of forking with threads: tqdm's monitor is handled
            warnings.simplefilter("ignore", DeprecationWarning)
            child.start()
        for fd in (out_w, err_w):
            os.close(fd)
        out_w = err_w = None
        send.close()
        relays = [threading.Thread(target=_relay, args=(fd, stream), daemon=True)
                  for fd, stream in ((out_r, sys.stdout), (err_r, sys.stderr))]
        for relay in relays:
            relay.start()
        first = here()
        try:
            message = pickle.loads(receive.recv_bytes())
            answered = True
        except EOFError:
            child.join()
            raise RuntimeError(f"{name} ran in a process of its own that ended without a result "
                               f"(exit code {child.exitcode}); run the pipeline again to redo it") from None
    finally:
        _end(child, answered, (out_w, err_w, *(() if relays else (out_r, err_r))), (send, receive), relays)
    if message[0] == "error":
        err = message[1]
        if isinstance(err, BaseException):
            raise err from RuntimeError(f"in {name}'s process:\n{message[2]}")
    return first, message[1]
