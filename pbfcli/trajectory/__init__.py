"""The trajectory file: a VTKHDF file that ParaView and PyVista open, plus pbf's own group.

- :mod:`.layout`: the file's structure (the only code that knows it)
- :mod:`.writer`: :class:`TrajectoryWriter`, one frame at a time, readable while it grows
- :mod:`.reader`: :class:`Trajectory`, also of a file being written or left by a killed run
- :mod:`.repair`: what a killed writer leaves and how ``--resume`` recovers from it
"""

from .layout import FORMAT_VERSION, MESSAGE_LEN, POINT_FIELDS, STATUS_LEN
from .reader import Trajectory
from .repair import (clear_write_flags, cut_to_complete_frames, hdf5_crash_signal, lookup3,
                     writer_alive)
from .writer import TrajectoryWriter, abandoned_files, quiet_abandoned_file_errors

__all__ = ["FORMAT_VERSION", "MESSAGE_LEN", "POINT_FIELDS", "STATUS_LEN", "Trajectory",
           "TrajectoryWriter", "clear_write_flags", "cut_to_complete_frames",
           "abandoned_files", "hdf5_crash_signal", "lookup3", "quiet_abandoned_file_errors",
           "writer_alive"]
