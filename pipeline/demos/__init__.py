"""Demonstrations in LIBERO's HDF5 format (and LeRobot datasets read as such): schema, reader, writer, and
generation with scripted experts.

Public API::

    open_demo_file(path) -> DemoFile          # validated metadata; DemoFile.demo(key) -> Demo
    find_demo_files(data_dir, suite) -> {task_name: Path}
    DemoFormatError                           # InputError naming file, demo and key
    DemoFileWriter, Episode                   # incremental, resumable, atomic writer
    DemoGenConfig, generate_demos(cfg)        # `pipeline demos`
"""

from pipeline.demos.reader import Demo, DemoFile, DemoFormatError
from pipeline.demos.sources import find_demo_files, open_demo_file
from pipeline.demos.writer import DemoFileWriter, Episode

__all__ = [
    "Demo",
    "DemoFile",
    "DemoFileWriter",
    "DemoFormatError",
    "Episode",
    "find_demo_files",
    "open_demo_file",
]
