"""The ArUco dictionaries vispos accepts, by name: the vocabulary of the config's
``aruco.dictionary`` and of ``vispos detect --dict`` / ``vispos markers --dict``.

Pure data and name handling (OpenCV only to build the dictionary object), so that the
config can validate names without the detector.
"""

from __future__ import annotations

import cv2

# OpenCV's predefined dictionaries, as the config spells them (``aruco.dictionary``)
ARUCO_DICTIONARIES = (
    "DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000",
    "DICT_5X5_50", "DICT_5X5_100", "DICT_5X5_250", "DICT_5X5_1000",
    "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000",
    "DICT_7X7_50", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000",
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9",
    "DICT_APRILTAG_36h10", "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12",
)




def canonical_dictionary(name: object) -> object:
    """The ARUCO_DICTIONARIES spelling of a dictionary name written another way: any case,
    with or without the ``DICT_`` prefix (``DICT_APRILTAG_36H11``, ``apriltag_36h11``,
    ``4x4_50``, as OpenCV's aliases and other tools write them); anything else unchanged
    (validation then names the allowed values)."""
    if not isinstance(name, str):
        return name
    key = name.strip().upper()
    key = key if key.startswith("DICT_") else "DICT_" + key
    for d in ARUCO_DICTIONARIES:
        if d.upper() == key:
            return d
    return name


def make_dictionary(name: str):
    """OpenCV predefined dictionary by name, in any spelling :func:`canonical_dictionary`
    takes (``DICT_4X4_50``, ``4x4_50``, ``apriltag_36h11``); ValueError naming the allowed
    values otherwise."""
    canon = canonical_dictionary(name)
    if canon not in ARUCO_DICTIONARIES:
        raise ValueError(f"unknown ArUco dictionary {name!r} (allowed: "
                         f"{', '.join(ARUCO_DICTIONARIES)}; any case, DICT_ optional)")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, canon))


def dictionary_size(name: str) -> int:
    """Number of ids in a predefined ArUco dictionary (any spelling of :func:`make_dictionary`)."""
    return int(make_dictionary(name).bytesList.shape[0])
