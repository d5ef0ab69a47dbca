"""The one physics model of hybrid-uav: pure functions over NumPy arrays, no I/O.

Everything that integrates, linearises, estimates or reconstructs the vehicle's physics calls into here. Importing this
package must not import pymavlink, mavsdk, rerun, pandas or dask.
"""
