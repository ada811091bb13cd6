"""Ablation sweeps over the encoder's input (issue 8: retarget corruptions).

* :mod:`crossbfm.sweeps.corruptions`: the four corruptions as pure functions on ``(T, 163)``
  canonical frames (numpy only);
* :mod:`crossbfm.sweeps.evaluate`: one grid point in the deployment or the training regime (torch);
* :mod:`crossbfm.sweeps.tracking`: the closed-loop tracking columns of a deployment grid point (mjlab);
* :mod:`crossbfm.sweeps.report`: CSV / Markdown table and PNG plot;
* :mod:`crossbfm.sweeps.graph`: :data:`SWEEP_STAGES` and :data:`SWEEP_TRACKING_STAGES`, the default
  graph up to the tracker plus :class:`crossbfm.stages.sweep.SweepStage` (or its tracking variant);
* :mod:`crossbfm.sweeps.cli`: ``pipeline sweep corruption``.
"""
