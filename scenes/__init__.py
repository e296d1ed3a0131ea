"""Data sources for training, evaluation and benchmarks, all behind `scenes.dataset.Dataset`.

`open_dataset(path)` recognises the synthetic layout written by `reloc synth`, the real RIO10
benchmark layout, the 7-Scenes folder (/work/shared/data/7scenes-redkitchen) and the committed
sample scene (scenes/sample/).
"""
from __future__ import annotations

import os

from scenes.dataset import Dataset, Frame, SceneMesh, SequenceRef

__all__ = ["open_dataset", "Dataset", "Frame", "SceneMesh", "SequenceRef"]


def open_dataset(path: str) -> Dataset:
    """The reader for the dataset folder at `path`; ValueError when no layout matches."""
    from scenes.rio10 import RIO10Dataset, is_rio10
    from scenes.samplescene import SampleDataset, is_sample
    from scenes.sevenscenes import SevenScenesDataset, is_sevenscenes
    from scenes.synthetic import SyntheticDataset, is_synthetic

    if not os.path.isdir(path):
        raise ValueError(f"{path}: not a folder")
    if is_synthetic(path):
        return SyntheticDataset(path)
    if is_sample(path):
        return SampleDataset(path)
    if is_sevenscenes(path):
        return SevenScenesDataset(path)
    if is_rio10(path):
        return RIO10Dataset(path)
    raise ValueError(f"{path}: not a synthetic (manifest.json), RIO10 (seqXX/seqXX_YY), 7-Scenes (frames/) "
                     "or sample-scene folder")
