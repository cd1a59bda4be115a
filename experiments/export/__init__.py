"""Exports of trial folders to other tools: :mod:`.opensim` (``exolift export opensim``)."""
