"""Clips of segments: rendering them (``render``), operations on frames (``frames``), the MP4
codec (``mp4``) and the two clips of a query (``pair``)."""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("frames", "mp4", "pair", "render"))
