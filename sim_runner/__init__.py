"""The simulator side of WM-VAE: PyBullet scenes, the Chamfer metric and data collection.

Only this package imports pybullet; training reads the collected HDF5 files through
:mod:`wmvae.data` without it.
"""
