"""Load balancing: equalizers that move the tasks' shares between frames (after Equalizer's).

``load``: the load equalizer, a pure function of (shares, last frame's busy times, settings) and
the ``LoadEqualizer`` the engine attaches to its root compound.
"""
