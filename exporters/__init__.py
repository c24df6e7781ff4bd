"""A model folder to its int8 copy (``quantize``). Builds on colde_core; imports no torch."""
