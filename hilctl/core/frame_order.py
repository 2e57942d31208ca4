"""The FBG frames' order, frame to frame: the demodulator's sequence number (u32 in the serial
protocol, so it wraps) and its timestamp. A wrap is no fault. A frame that repeats or goes
back in sequence, or whose timestamp goes back or leaps ahead, is a counted fault (the
loop says so once a burst, and uses the frame: its wavelengths are still a measurement);
frames missing between two are counted as lost."""

from __future__ import annotations

from dataclasses import dataclass

#: The serial frame's sequence field is a u32.
SEQUENCE_MODULUS = 1 << 32
#: A timestamp this far beyond the last frame's (ns) is a jump of the demodulator's clock,
#: not a late frame (frames come every millisecond).
CLOCK_JUMP_NS = 1_000_000_000


@dataclass
class FrameOrder:
    last_sequence: int | None = None
    last_stamp_ns: int | None = None
    lost: int = 0  # frames missing between two in sequence
    faults: int = 0  # frames out of order: repeated, back in sequence, a clock back or ahead

    def check(self, sequence: int, stamp_ns: int) -> str:
        """This frame against the last one: "" if in order, else what is wrong."""
        why = ""
        if self.last_sequence is not None:
            delta = (sequence - self.last_sequence) % SEQUENCE_MODULUS
            if delta == 0:
                why = f"sequence {sequence} repeated"
            elif delta > SEQUENCE_MODULUS // 2:
                why = f"sequence went back, {self.last_sequence} → {sequence}"
            else:
                self.lost += delta - 1
        if not why and self.last_stamp_ns is not None:
            step = stamp_ns - self.last_stamp_ns
            if step < 0:
                why = f"timestamp went back {-step / 1e6:.3f} ms"
            elif step > CLOCK_JUMP_NS:
                why = f"timestamp jumped {step / 1e9:.3f} s ahead"
        self.last_sequence, self.last_stamp_ns = sequence, stamp_ns
        self.faults += bool(why)
        return why
