"""ColDE core: the leaf of the stack.

Types (Intrinsics, Frame), pure geometry, the colde-seq dataset format and its readers,
and the synthetic colon phantom. numpy-first; no web code, and no torch outside
``colde_core.train``.
"""
