"""parrender: a parallel polygon renderer after Equalizer's eqPly.

Packages: ``mesh`` (PLY, kd-tree, cache), ``render`` (EGL context, camera, culling, drawing),
``parallel`` (shared memory, workers, engine, compositing), ``decomp`` (compound configs).
Nothing here touches OpenGL at import time: contexts are created only inside the process that uses them.
"""

__version__ = "0.1.0"
