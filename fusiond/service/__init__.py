"""The daemon's I/O shell (floor 3): sockets, leases, status socket, sd_notify, signals.

The estimator itself is :mod:`fusiond.core.fusion` (pure); this package only moves
datagrams in and poses out.  It never imports torch.
"""
