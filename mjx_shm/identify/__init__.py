"""Which parameters the gains determine (issue 23): sensitivities, Gauss-Newton information,
confidence intervals and recovery studies of a fit.

Modules, in pipeline order:
  (the criterion's weighted residuals are `mjx_shm.criterion.residuals`, the log coordinates
  of the parameters with their Table 3-5 bounds `mjx_shm.search.space`: the sweep's
  least-squares fit uses both too)
  jacobian.py     batched central-difference and forward-mode autodiff Jacobians, their comparison
  information.py  J^T J, its eigen-decomposition, standard errors, 95 % intervals, labels
  excitation.py   the intervals' excitation term: the model with other excitation seeds
  recovery.py     hidden sets -> SYNTHETIC references -> batched Levenberg-Marquardt fits -> coverage
  figures.py      sensitivity heat map, correlation matrix, interval bars (matplotlib)
  study.py        the whole analysis at one parameter set, written to a folder (identify.parquet)

See docs/identify.md.
"""
