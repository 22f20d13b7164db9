"""servotune.hil: run a verified controller in the loop with a rig (seed 001 ch. 3.5-3.6, 5.7).

:func:`run` steps any Controller against an I/O backend (virtual rig, UDP rig server, NI DAQ
card) at a fixed rate with safety checks, streaming logs and optional on-line RLS;
:func:`compare` sets a logged run next to its off-line simulation (seed 001 Table 5.7).
"""

from servotune.hil.clock import SimulatedClock, Ticker, realtime
from servotune.hil.io import open_backend
from servotune.hil.log import LogWriter, read_log, table57_stats
from servotune.hil.runner import (
    Comparison,
    RunResult,
    compare,
    disturbance_signal,
    profile_reference,
    run,
    run_profile,
)
from servotune.hil.safety import Fault, SafetyConfig

__all__ = ["run", "run_profile", "profile_reference", "RunResult", "compare", "Comparison",
           "disturbance_signal", "SafetyConfig", "Fault", "Ticker", "SimulatedClock",
           "realtime", "LogWriter", "read_log", "table57_stats", "open_backend"]
