"""Studies: experiments that run the library and write ``results/``.

They are not part of the calibration API a user imports. Each study splits
into *compute* (returns DataFrames or dataclasses) and *render* (Markdown,
figures); a claim of the thesis is data (:class:`~casadical.studies.claims.Claim`,
a row of ``results/claims.csv``) built next to the computation that supports it.

- :mod:`casadical.studies.reproduce` — driver of the thesis reproduction (``casadical reproduce``, REPORT.md);
- :mod:`~casadical.studies.thesis_gmf`, :mod:`~casadical.studies.thesis_puma`,
  :mod:`~casadical.studies.thesis_conditioning`, :mod:`~casadical.studies.thesis_precision`,
  :mod:`~casadical.studies.thesis_varpro` — the thesis's sec. 5, section by section;
- :mod:`~casadical.studies.param_count`, :mod:`~casadical.studies.multistart`,
  :mod:`~casadical.studies.pose_count`, :mod:`~casadical.studies.tool_orientation` — further claims
  (sec. 2.3.2, 3.3, 2.2, 4.3);
- :mod:`~casadical.studies.claims`, :mod:`~casadical.studies.render` — the claim row and the renderers;
- :mod:`casadical.studies.compare` (compute) and :mod:`casadical.studies.compare_report` (render) —
  Monte Carlo solver comparison (convergence basins, distinct minima, times); both import the design and
  table layout from :mod:`casadical.studies.compare_design`, and render never imports compute.
"""
