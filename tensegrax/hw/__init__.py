"""Hardware adapter: the real tower behind the simulator's ``measure(u) -> y`` interface.

ROS 2 is not installable from the package index, so the adapter speaks ROS 2's DDS wire format
itself through Cyclone DDS (``pip install tensegrax[hardware]``): :mod:`.msgs` (ROS 2 message types
and topic naming), :mod:`.config` (topics, frames, safety limits), :mod:`.robot`
(:class:`HardwareRobot`), :mod:`.emulator` (the simulator behind the same topics).
"""
