"""Identification: the patient's ankle axes from a session (a stage: imports only the shared domain).

Public API (import from the modules; ``identification.design`` and ``identification.fit`` are
also the names of functions, so the package does not re-export them):

* :func:`identification.fit.identify` ``(session, encoders) -> Identification`` — maximum
  likelihood (or the paper's estimator) with Ipopt; :func:`identification.robust.identify_robust`
  with a robust loss and backlash offsets; :func:`identification.continuous.identify_session`
  for a continuous sweep (the platform encoder's lag estimated and compensated).
* :func:`identification.design.design` and :func:`identification.sequential.redesign_for_prior`
  — the excitation poses (A-optimal over a prior, inside the ROM along the path; the first stage
  safe for 99.9 % of the prior, :mod:`identification.path_safety`); :func:`identification.fisher.crb`
  — the Cramér-Rao bound of a pattern.
* :func:`identification.report_text.summary` — the text the ``identify`` command prints.
"""
