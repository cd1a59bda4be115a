"""MJCF templates, tables and catalogues shipped with exolift (package data)."""
