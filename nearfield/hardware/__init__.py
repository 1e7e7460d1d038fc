"""Real hardware: quantised phase shifters and attenuators, and calibration errors."""

from nearfield.hardware.certificate import (
    EmissionTiles,
    EmittedBound,
    certified_emitted_power,
    emission_tiles,
    emitted_bound,
)
from nearfield.hardware.model import Codes, Hardware, emitted_weights, nearest_codes
from nearfield.hardware.quantiser import QuantiserTaps, quantise, quantiser_taps

__all__ = [
    "Codes",
    "EmissionTiles",
    "EmittedBound",
    "Hardware",
    "QuantiserTaps",
    "certified_emitted_power",
    "emission_tiles",
    "emitted_bound",
    "emitted_weights",
    "nearest_codes",
    "quantise",
    "quantiser_taps",
]
