"""SpeechAct streaming driver: live speech to whole-body SMPL-X motion for robots and avatars.

This is the root of the ``speechact`` namespace. Its subpackages live in the repository's
top-level folders (``model/``, ``driver/``, ``retarget_robot/``, ``sim/``, ``config/``) and are
mapped under it by ``setup.py``; this folder is called ``speechact_root/`` so that a checkout
never has a ``speechact/`` folder that would hide the installed package.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("speechact")
except PackageNotFoundError:  # imported from a tree that was never installed
    __version__ = "0+unknown"
