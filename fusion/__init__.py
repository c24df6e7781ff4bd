"""Reconstruction: pose tracking, TSDF fusion, mesh extraction and hole detection, tied
into the per-session ``Reconstruction`` step. Builds on colde_core; no web code."""
