"""Studies: experiments that run the library and write ``results/``.

They are not part of the calibration API a user imports; each study splits into
*compute* (returns tables) and *render* (Markdown, figures).

- :mod:`casadical.studies.reproduce` — the thesis's sec. 5, claim by claim;
- :mod:`casadical.studies.compare` — Monte Carlo solver comparison (convergence basins, times).
"""
