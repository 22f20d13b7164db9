"""The source documents' case studies, end to end, as ``servotune reproduce`` runs them.

Each study is a module with one function::

    run(out_dir: pathlib.Path, *, quick: bool = False, seed: int = 0,
        log: Callable[[str], None] = print) -> dict

that writes its files under ``out_dir/<study>/`` and returns a JSON-able dict with
``"figures"`` (``[{"file", "caption"}]``, paths relative to ``out_dir``), ``"tables"``
(``[{"title", "columns", "rows"}]``), ``"published_vs_run"``
(``[{"quantity", "published", "this_run", "note"}]``), optionally ``"stages"``
(``[{"name", "status", "seconds", "message"}]``; a failed stage makes the study
``"partial"``) and the study's numbers. :mod:`servotune.report.html` renders it.

- :mod:`servotune.studies.ehs`: the EHS paper, H-infinity loop shaping and the PSO PI controller
  of the electro-hydraulic servo.
- :mod:`servotune.studies.pneumatic`: the pneumatic thesis, identification, PID tuning and the
  real-time loop of the servo-pneumatic rig, on the virtual rig.
"""
