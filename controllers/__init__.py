"""Path-tracking controllers; importing the package registers them all (kind "controller")."""
from controllers.lqr import LQR
from controllers.mpc import KinematicMPC
from controllers.pure_pursuit import PurePursuit
from controllers.stanley import Stanley

__all__ = ["LQR", "KinematicMPC", "PurePursuit", "Stanley"]
