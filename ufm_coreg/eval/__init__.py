"""Pair-level evaluation: metrics (MMA, corner error, AUC, H/V/HV RMSE), pair sets, runner, reports.

Submodules load on use: ``ufm_coreg.eval.metrics`` is pure numpy (+ OpenCV for the robust fit).
"""
