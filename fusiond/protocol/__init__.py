"""Protocol v1, the wire every component of fusiond speaks: one MessagePack map per UDP datagram.

The contract is written out in ``docs/PROTOCOL.md``; this package is its single implementation, one concept
per module:

- :mod:`fusiond.protocol.limits`: the version, sizes and ranges a datagram must respect (``Limits``), and
  the rejections (``ProtocolError`` and its ``REASONS``);
- :mod:`fusiond.protocol.messages`: the message types (``Imu``, ``Dmp``, ``Pos``, ``Pose``, ``Sub``,
  ``Unsub``, ``Ack``), the pose flags and the pose's Euler angles (``quat_to_ypr_deg``);
- :mod:`fusiond.protocol.codec`: ``encode`` and the validating ``decode`` (the daemon's hot path).

Each name is imported from its module (this package re-exports none), so every name has one home.
"""
