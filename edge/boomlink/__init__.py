"""The boom link: CAN protocol (DBC + AUTOSAR E2E profile 2) between the edge service and
the hydraulic boom controller, and a simulated controller for tests and the default config.

See docs/boom-link.md for the wire contract a controller vendor implements.
"""

from edge.boomlink.admission import REFUSE_REASONS
from edge.boomlink.bus import CAN_ERROR_KINDS
from edge.boomlink.codec import REJECT_REASONS, BoomState, dbc_path
from edge.boomlink.controller_sim import SimBoomController
from edge.boomlink.link import BoomLink

__all__ = [
    "CAN_ERROR_KINDS",
    "REFUSE_REASONS",
    "REJECT_REASONS",
    "BoomLink",
    "BoomState",
    "SimBoomController",
    "dbc_path",
]
