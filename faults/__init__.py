"""Fault plans and their injectors; imports ``agents``, never ``sim``."""
