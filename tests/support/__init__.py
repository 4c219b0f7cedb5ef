"""Helpers shared by the test tiers (importable as `support`: tests/conftest.py's folder is on
sys.path). Nothing here replaces a real component where the real one runs."""
