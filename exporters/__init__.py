"""Artifacts out: torch networks to ONNX (with a parity check), meshes to PLY/OBJ/GLB,
trajectories to TUM, hole reports to JSON. Builds on colde_core."""
