"""Live streams of tracked animation to other programs: VMC over OSC/UDP, Live Link Face over UDP.

Nothing here opens a socket on import: a sender exists only when a caller builds one with an
explicit destination (``torchface.stream.net.parse_host_port`` reads ``HOST[:PORT]``).
"""

from __future__ import annotations

from torchface.stream.livelink import LiveLinkSender
from torchface.stream.net import DestinationError, parse_host_port
from torchface.stream.vmc import VmcSender, vrm_presets

__all__ = ["DestinationError", "LiveLinkSender", "VmcSender", "parse_host_port", "vrm_presets"]
