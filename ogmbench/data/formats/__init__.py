"""Readers and writers of raw dataset file formats that need no heavy framework."""
