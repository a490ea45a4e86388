"""fusiond: real-time visual-inertial navigation for maglev haptic interaction."""

__version__ = "0.1.0"
