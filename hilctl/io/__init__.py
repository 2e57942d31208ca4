"""Adapters to the outside: CAN buses (python-can), the lockstep bus pair, the DBC codec, the
FBG demodulators and hilctl's side of the end effector's commands.
"""
