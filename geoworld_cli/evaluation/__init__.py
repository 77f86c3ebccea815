"""Evaluation: planning metrics (``metrics.py``) and result tables (``report.py``)."""
