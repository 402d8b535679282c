"""The test bench, apart from the library: what the paper's experiments need, not what a fit needs.

- :mod:`mmcsa_sym.bench.datasets`: seeded synthetic clouds with their exact sheets;
- :mod:`mmcsa_sym.bench.metrics`: scores of a fit against that truth (the paper's eq. (14));
- :mod:`mmcsa_sym.bench.reproduce`: the reproduction of Sect. 5 (``mmcsa-sym reproduce``);
- :mod:`mmcsa_sym.bench.walls`: thin walls of any shape (shells, tubes, bends, bowls) with exact
  sides and thickness, for the surface stage;
- :mod:`mmcsa_sym.bench.m3c2`: M3C2 (py4dgeo), the peer of the thickness map.

Nothing in the core package imports from here, except the ``demo`` and
``reproduce`` commands of the command line.
"""
