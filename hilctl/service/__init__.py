"""The daemon on the lab PC: the service itself, its control socket and CAN heartbeat threads,
sd_notify and logs.
"""
