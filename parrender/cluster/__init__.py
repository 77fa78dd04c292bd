"""Beyond one machine: ranks that each render a part of a frame and composite between them.

``comm`` is the one communicator interface that hides MPI (IceT's design): ``MPICommunicator`` over
mpi4py and ``ThreadCommunicator``, an in-process stand-in over threads and queues for fast tests.
``sparse`` holds run-length-encoded images (IceT's sparse images) and the numba kernels that
encode, split, merge and decode them without decompressing. ``compositing`` holds the strategies
between ranks (direct-send, binary-swap, radix-k), one module each, by name in ``STRATEGIES``.
"""
