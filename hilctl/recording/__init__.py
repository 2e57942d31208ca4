"""Each run recorded as one MCAP file, ``run.mcap``, and the daemon's live view.

The run's process does as little as it can: its :class:`Recording`, the loop's observer,
puts the rows, CAN frames and FBG frames into shared columns (:mod:`.rings`: stores and a
count, no serialisation) and its events into a pipe. A recorder process (:mod:`.process`,
one per owner: a session's worker, the daemon) reads them and writes the MCAP through
foxglove-sdk (:mod:`.writer`, :mod:`.encode`), whose one ``log()`` path also feeds the
Foxglove WebSocket server of ``[live]`` (:mod:`.live`). The topics are in :mod:`.topics`.

::

    with RecorderProcess() as recorder:                 # the owner's, for all its runs
        recording = Recording.start(recorder, run_dir, cfg, plan, metadata, lockstep=True)
        run_lockstep(cfg, observer=recording)           # the loop tells it everything
        meta["recording"] = recording.close()           # the recorder finishes the file
"""

from hilctl.recording.process import RecorderProcess
from hilctl.recording.run import Recording, RecordingLost

__all__ = ["RecorderProcess", "Recording", "RecordingLost"]
