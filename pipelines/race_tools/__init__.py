"""Helpers of ``pipelines/race.py``: the race's frames and metric, and the peers' drivers.

``frames`` makes the truth scenes and renders them from three sources; ``pepe_worker``
runs inside pepe's own virtual environment; ``pegs_fit.m`` runs PeGS2's solver in
Octave (both peers' code stays outside this repository).
"""
