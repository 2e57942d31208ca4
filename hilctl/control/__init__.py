"""The control loop: its lifecycle and the order of a cycle, the force controllers by name,
real-time runs, and a run's figures.
"""
