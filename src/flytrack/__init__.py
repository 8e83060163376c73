"""flytrack: automated 3D tracking of insect body and wing motion from multi-camera video.

The method is that of Fontaine, Zabala, Dickinson & Burdick (2009), J. Exp. Biol. 212:1307.
"""

__version__ = "0.1.0"
