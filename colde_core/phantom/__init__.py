"""The synthetic colon phantom: geometry, appearance, camera path, renderer, sequence writer.

``simulate(config, out)`` writes one ``colde-seq`` folder with every ground-truth file; the
``colde-sim`` command is its thin entry point.
"""

from colde_core.phantom.simulate import PhantomConfig, simulate

__all__ = ["PhantomConfig", "simulate"]
