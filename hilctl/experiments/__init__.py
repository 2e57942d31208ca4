"""What a researcher runs: lockstep simulation against firmware_sim, sessions, reports, the FBG
workflows, and firmware_sim as a child process.
"""
