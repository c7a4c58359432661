"""SIGTERM and SIGINT: both stop a run as Ctrl-C does (:func:`_stop_on`), except where a stop
would do harm — Blender's start, and a commit's renames — which hold them off until it is done
(:func:`_signals_held`)."""

import contextlib
import signal

#: The signal that stopped the run (SIGTERM, SIGINT), once one has.
_signalled = None
#: While :func:`_signals_held` holds them off: the signals that came meanwhile, else None.
_held = None
#: A signal held through a commit, raised by :func:`_honour_held_signal` once its record is kept.
_deferred = None

_HELD_SIGNALS = {signal.SIGTERM, signal.SIGINT}


def _stop_on(signum, frame):
    """SIGTERM and SIGINT handler: stop as Ctrl-C does, so that staged files are discarded and
    --jobs workers stopped (SIGTERM's default action would kill the process and leave both
    behind). While :func:`_signals_held` holds them off, only noted (a signal delivered to another
    thread, which the mask of this one does not stop)."""
    global _signalled
    if _held is not None:
        _held.append(signum)
        return
    _signalled = signum
    raise KeyboardInterrupt


@contextlib.contextmanager
def _signals_held(defer=False, keep=False):
    """Hold SIGTERM and SIGINT off while the body runs, then stop the run if one came meanwhile.

    For the windows where a KeyboardInterrupt does harm: Blender's start (``import bpy`` runs its
    load_scripts, which catches the exception and goes on: the run was done to the end and exited
    0, or left numpy half imported and crashed with SIGSEGV or failed its input with a bogus
    error) and Lapis' registration; a commit's renames (stopped halfway, some of the files were
    in place while the run said none were); and clean-ups, above all those of a run that a
    signal is stopping already, which a second Ctrl-C cut short (a --jobs run's workers left
    running, temporary files and folders left). The signals are blocked in this thread
    (``pthread_sigmask``: Blender's threads started meanwhile inherit that) and noted by the
    handler when another thread gets one; a pending one is taken (``sigwait``) and raised as the
    handler would, at the end, or with ``defer`` only when :func:`_honour_held_signal` is called.
    With ``keep`` too, a body that ends normally leaves them held until then (the caller keeps the
    record of what the commit wrote first); one that raises lets them go, and the exception
    through. SIGTERM wins over SIGINT."""
    global _held, _held_since
    if _held is not None:  # (held already)
        yield
        return
    _held = []
    mask = hasattr(signal, "pthread_sigmask")
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_SIGNALS) if mask else None
    ended = False
    try:
        yield
        ended = True
    finally:
        if defer and keep and ended:
            _held_since = (previous,)  # (let go by _honour_held_signal)
        else:
            _let_signals_go(previous)
            if not defer:
                _honour_held_signal()


#: ``(mask,)``: the signal mask from before a deferred hold (:func:`_signals_held`) that is still
#: open (None in it without ``pthread_sigmask``), else None.
_held_since = None


def _let_signals_go(previous):
    """End a hold: take the pending signals, put the mask back to ``previous``, and note which came."""
    global _held, _deferred
    if previous is not None:
        for signum in sorted(signal.sigpending() & _HELD_SIGNALS):
            signal.sigwait({signum})
            _held.append(signum)
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
    came, _held = _held, None
    if came and _deferred is None:
        _deferred = signal.SIGTERM if signal.SIGTERM in came else came[0]


def _honour_held_signal():
    """End a deferred hold if one is open, and stop the run (KeyboardInterrupt, as :func:`_stop_on`)
    if a signal was held off meanwhile."""
    global _signalled, _deferred, _held_since
    if _held_since is not None:
        (previous,), _held_since = _held_since, None
        _let_signals_go(previous)
    if _deferred is not None:  # (SIGTERM wins, also over the signal that stopped the run before)
        _signalled = signal.SIGTERM if signal.SIGTERM in (_signalled, _deferred) else _deferred
        _deferred = None
        raise KeyboardInterrupt


@contextlib.contextmanager
def _signals_dropped():
    """Hold SIGTERM and SIGINT off while the body runs, and then forget those that came: for the
    end of a run whose exit code is known (the line of a stopped run, the --report), which a
    signal could only cut short, with a traceback and an exit code that was not the run's (its
    report unwritten, or saying another). Past it, :func:`main.run_as_script` ignores them."""
    global _deferred
    if _held is not None:  # (held already: by a commit, until its caller honors it)
        yield
        return
    before = _deferred  # (one a failed commit held is still to be honoured)
    try:
        with _signals_held(defer=True):
            yield
    finally:
        _deferred = before
