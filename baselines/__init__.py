"""Baseline forecasters of the LOPR paper's table. Imports ``ogmbench`` only."""
