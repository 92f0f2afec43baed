"""The virtual map of a mission's prior, kept beside the prior's recording.

A mission's first virtual map is a function of the prior exploration's graph and occupancy map,
the mapper's parameters and the builder's code alone, all known before the mission starts (the
mapper builds it from the prior, before any message of the run: services/mapper/core.py). On the
marina it takes half a second, every mission. So the mapper keeps it beside the recording, in
`<name>.prior-vmap.npz` (as shared/prior.py keeps the prior's own compact copy): its encoded
payload and a digest of everything it was built from. A digest that differs (another prior,
other parameters, an edited builder, another numpy or numba) means building it again, and
writing it afresh.
"""

from __future__ import annotations

import dataclasses
import hashlib
import zipfile
from pathlib import Path

import numba
import numpy as np

from vmnav.services.mapper import builder, sci
from vmnav.services.mapper.builder import VirtualMapParams, build
from vmnav.shared.messages import MessageError, OccupancyGrid, PoseGraph, VirtualMap
from vmnav.shared.prior import save_beside

FORMAT = 1


def cache_path(recording: Path) -> Path:
    """Where the virtual map of the prior in `recording` is kept."""
    return Path(recording).with_suffix(".prior-vmap.npz")


def inputs_digest(graph: PoseGraph, occupancy: OccupancyGrid, params: VirtualMapParams) -> str:
    """A digest of everything the prior's virtual map is built from."""
    h = hashlib.sha256()
    for part in (str(FORMAT).encode(), graph.encode(), occupancy.encode(),
                 repr(dataclasses.astuple(params)).encode(),
                 Path(builder.__file__).read_bytes(), Path(sci.__file__).read_bytes(),
                 np.__version__.encode(), numba.__version__.encode()):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()


def prior_map(recording: Path, graph: PoseGraph, occupancy: OccupancyGrid,
              params: VirtualMapParams) -> VirtualMap:
    """The virtual map of the prior (stamped 0): read from beside the recording when it was
    built from the very same inputs, else built (and kept, where the directory can be written)."""
    path, digest = cache_path(recording), inputs_digest(graph, occupancy, params)
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["digest"]) == digest:
                return VirtualMap.decode(z["payload"].tobytes())
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, MessageError):
        pass  # absent, cut short, or of another layout
    vmap = build(graph, occupancy, params, 0)
    save_beside(path, {"digest": np.array(digest),
                       "payload": np.frombuffer(vmap.encode(), np.uint8)})
    return vmap
