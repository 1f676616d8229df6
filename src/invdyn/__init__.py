"""invdyn: inverse dynamic drive-cycle simulation of vehicle power trains.

The method of Froberg & Nielsen, "Efficient Drive Cycle Simulation", IEEE TVT 57(3), 2008:
an implicit driver (the cycle smoothed by a compact bump kernel with analytic derivatives)
plus stable inversion of the power-train model. Shipped as FMI 2.0 co-simulation FMUs.
"""

__version__ = "0.1.0"
