"""servotune.hil: run a verified controller in the loop with a rig (pneumatic thesis, 3.5-3.6, 5.7).

:func:`run` steps any Controller against an I/O backend (virtual rig, UDP rig server, NI DAQ
card) at a fixed rate with safety checks, streaming logs and optional on-line RLS;
:func:`compare` sets a logged run next to its off-line simulation (the pneumatic thesis' Table 5.7).
"""

import importlib

#: where each public name lives; loaded on first use so that a process needing only part of
#: the loop (the rig server, the CLI's parser) does not import python-control and matplotlib
#: through the runner (start-up)
_WHERE = {
    "SimulatedClock": "clock", "Ticker": "clock", "realtime": "clock",
    "open_backend": "io",
    "LogWriter": "log", "read_log": "log", "table57_stats": "log",
    "Comparison": "runner", "RunResult": "runner", "compare": "runner",
    "disturbance_signal": "runner", "profile_reference": "runner", "run": "runner",
    "run_profile": "runner",
    "Fault": "safety", "SafetyConfig": "safety",
}

__all__ = ["run", "run_profile", "profile_reference", "RunResult", "compare", "Comparison",
           "disturbance_signal", "SafetyConfig", "Fault", "Ticker", "SimulatedClock",
           "realtime", "LogWriter", "read_log", "table57_stats", "open_backend"]


def __getattr__(name: str):
    where = _WHERE.get(name)
    if where is None:
        raise AttributeError(f"module 'servotune.hil' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"servotune.hil.{where}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
