"""Test helper: a frames store (raw frames + proprio + actions) of some demos, as `pipeline encode --kind frames`
writes it."""

from __future__ import annotations

from featurestore.store import FeatureStore
from pipeline.encode import EncodeConfig, run_encode
from pipeline.encoders import EncoderSpec
from train.protocols import DemoCounts


def encode_frames(data: str, suite: str, tasks: list[str], path: str, demos: DemoCounts) -> FeatureStore:
    spec = EncoderSpec("frames")
    return run_encode(EncodeConfig(spec, str(data), str(path), suite, tuple(tasks), workers=0, demos=demos))
