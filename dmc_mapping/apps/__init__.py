"""Application-level commands: whole runs that wire the lower layers together.

``demo`` (map one sample traversal, localize another, compare with a distance map) needs the
nodes, the datasets and the evaluation at once, and ``map`` (``info``, ``export``) a command line
over the map store and the bag writer; neither belongs to one of those layers, so they live here,
on top (the layer contract is in ``.importlinter``).
"""
