from __future__ import annotations

import torch

from predictors.cache import MIN_WRITE, FeatureCache


def test_a_key_asked_for_twice_is_computed_once(tmp_path):
    # the same prompt twice in one batch (a parked car's samples) runs the encoder once; stored and read back alike
    computed: list[str] = []

    def compute(idx: list[int]) -> list[torch.Tensor]:
        computed.extend(keys[i] for i in idx)
        return [torch.full((3,), float(ord(keys[i][0]))) for i in idx]

    keys = ["a", "b", "a", "c", "b", "a"] + [f"k{i}" for i in range(MIN_WRITE)]
    values = FeatureCache("stage", tmp_path).fetch(keys, compute)
    assert sorted(computed) == sorted(set(keys))
    assert [v[0].item() for v in values[:6]] == [float(ord(k)) for k in "abacba"]
    again = FeatureCache("stage", tmp_path).fetch(keys, compute)  # a new process: everything from disk
    assert sorted(computed) == sorted(set(keys))
    assert all(torch.equal(u, v) for u, v in zip(values, again))
