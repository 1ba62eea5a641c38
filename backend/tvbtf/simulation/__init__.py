"""What stands in for a real dome: analytic aging materials (materials), the dome simulator that
writes raw footage with ground truth (simulate), packages straight from a model (synth).

Nothing in acquisition or compression imports this package (tests/test_source_rules.py)."""
