"""firmware_sim: the plant simulator standing in for the robot's end effector.

Its physics is deliberately independent of the controller's model (spec §3): the needle is a
finite-element Euler–Bernoulli beam, not the Ritz expansion ``hilctl.core.needle`` uses.
"""
