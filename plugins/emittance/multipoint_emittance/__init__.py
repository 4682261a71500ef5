"""Quad-scan emittance plugin for multipoint."""
