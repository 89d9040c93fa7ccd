"""The main job: measured navigation and emulated Orin cost, side by side, for every variant.

``edgenav profile`` runs the seven variants of a trained LAM on the same test episodes and
prices every step's exit layer on an emulated Jetson (``orin_emu``); ``edgenav sweep NAME``
runs the paper's other studies through the same machinery. The pieces:

- ``spec``: what one cell of a study is (``EvalSpec``: which model navigates where;
  ``EmuSpec``: which architecture is priced on which device) and how it splits into units of
  work (a variant on one seed's chunk of episodes with a fixed slot count; one emulation of a
  seed's depth trace), each independent of the worker that runs it.
- ``navigate`` / ``pricing``: what a worker does with a unit.
- ``execute``: one process, a process pool or a Dask cluster, with a progress bar.
- ``store``: the ``results/<run-id>/`` folder, atomic writes and ``--resume``.
- ``summary``, ``plots``, ``report``, ``paper``: Table 1, paired tests, figures, report.md/html.
- ``sweeps``: the registry of studies (each entry builds its cells, its table and its plot).
"""
