"""Helpers shared by several test modules: plain functions and constants, no tests.

- :mod:`tests.helpers.naive`: naive pure-Python oracles of the ``tasks`` kernels;
- :mod:`tests.helpers.walls`: the paper's synthetic wall for the surface tests;
- :mod:`tests.helpers.ptxscans`: random PTX scans for the reader tests;
- :mod:`tests.helpers.fixtures`: where the fixtures written by other software are.

Test modules import from here (never from each other); ``tests/conftest.py`` turns the
fixture folders into pytest fixtures.
"""
