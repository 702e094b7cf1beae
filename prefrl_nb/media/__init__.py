"""Clips: rendering segments, operations on frames, and MP4 encoding."""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("clips",))
