"""Independent random streams spawned from a scenario's seed.

Every random draw of a run comes from one of these Generators, so the same configuration
and seed give the same numbers bit for bit, whatever the executor:

==========  =====================================================================
stream 0    record: the taught views' pixel noise or rendered-image noise
stream 1    reference: the view captured at F* (``reference.real_points``)
stream 2    servo: every servo frame's measurement noise
stream 3    the textured scene's feature selection
stream 4    a study's per-seed perturbation draws (:mod:`tfvs_cli.config.perturbations`)
stream 5    replay: the pixel noise added to a recorded log's frames in an open-loop
            replay study (:mod:`tfvs_cli.pipeline.replay_open_loop`)
==========  =====================================================================
"""

from __future__ import annotations

import numpy as np

STREAM_RECORD, STREAM_REFERENCE, STREAM_SERVO, STREAM_TEXTURE = 0, 1, 2, 3
#: Stream 4 is config.perturbations.STREAM_PERTURBATION (config sits below world).
STREAM_REPLAY = 5


def rng_for(seed: int, stream: int) -> np.random.Generator:
    """The Generator of one stream of a seeded scenario (child ``stream`` of the seed's
    SeedSequence; the same whatever the number of children spawned)."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(stream + 1)[stream])
