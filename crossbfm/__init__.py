"""CrossBFM: a shared latent behaviour space for many humanoid robots.

Conventions used throughout the package:

* World frame: Z-up, right-handed, metres; time in seconds, rates in Hz.
* Quaternions are ``wxyz`` (MuJoCo's order) everywhere; converters at the boundaries say so.
* Name suffixes give frames: ``_w`` world, ``_root`` root body frame, ``_heading`` root frame
  with roll and pitch removed (yaw only).
"""

from crossbfm.errors import CrossBFMError

__all__ = ["CrossBFMError", "__version__"]
__version__ = "0.1.0"
