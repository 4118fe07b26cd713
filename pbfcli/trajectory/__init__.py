"""The trajectory file: a VTKHDF file that ParaView and PyVista open, plus pbf's own group.

- :mod:`.layout`: the file's structure (the only code that knows it), its checks of a frame
- :mod:`.hdf5`: opening files with every wait bounded
- :mod:`.writer`: :class:`TrajectoryWriter`, one frame at a time, readable while it grows
- :mod:`.reader`: :class:`Trajectory`, also of a file being written or left by a killed run;
  what verifies and where ``--resume`` may continue
- :mod:`.repair`: what a killed writer leaves, and checks of a file in a child process
- :mod:`.lock`: :class:`OutputLock`, one writer per file
"""

from .layout import FORMAT_VERSION, MESSAGE_LEN, POINT_FIELDS, STATUS_LEN
from .lock import OutputLock, lock_path
from .reader import ResumePoint, Trajectory, Verification
from .repair import IsolationFailed, clear_write_flags, isolated, lookup3, writer_alive
from .writer import TrajectoryWriter, abandoned_files, part_path

__all__ = ["FORMAT_VERSION", "MESSAGE_LEN", "POINT_FIELDS", "STATUS_LEN", "IsolationFailed",
           "OutputLock", "ResumePoint", "Trajectory", "TrajectoryWriter", "Verification",
           "abandoned_files", "clear_write_flags", "isolated", "lock_path", "lookup3",
           "part_path", "writer_alive"]
