"""Measuring what the pipeline made: against ground truth and references (evaluate), hold-out
prediction of aging steps (holdout), pictures for a quick look (montage)."""
