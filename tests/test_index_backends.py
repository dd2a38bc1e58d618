"""Descriptor index backends: faiss and numpy brute force return the same neighbours."""
from __future__ import annotations

import numpy as np
import pytest

from loopclosure.index import DescriptorIndex
from test_index import EuclideanDescriptor as Euclidean, desc


@pytest.mark.parametrize("dim", [20, 256])
def test_faiss_and_numpy_give_the_same_top_k(dim):
    pytest.importorskip("faiss")
    rng = np.random.default_rng(dim)
    keys = rng.normal(size=(1500, dim)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    indexes = [DescriptorIndex(Euclidean(), num_candidates=10, exclusion_keyframes=50, exclusion_seconds=0.0,
                               rebuild_every=64, backend=b) for b in ("faiss", "numpy")]
    assert [ix.backend for ix in indexes] == ["faiss", "numpy"]
    compared = 0
    for i, key in enumerate(keys):
        outs = [ix.query(i, float(i), desc(key)) for ix in indexes]
        for ix in indexes:
            ix.add(i, float(i), desc(key))
        if i % 37 == 0 and i > 60:
            assert [c.match for c in outs[0]] == [c.match for c in outs[1]]
            assert np.allclose([c.distance for c in outs[0]], [c.distance for c in outs[1]], atol=1e-5)
            assert len(outs[0]) == 10
            compared += 1
    # a query the faiss index must answer from its flat part and tail together, and a past one (prefix shrinks)
    query = desc(keys[123] + 0.01 * rng.normal(size=dim))
    for at in (len(keys), 400):
        a, b = (ix.query(at, float(at), query) for ix in indexes)
        assert [c.match for c in a] == [c.match for c in b]
        assert a[0].match == 123
    assert compared > 30


def test_exact_against_sorting_everything():
    """The numpy path's shortlist by |x|^2 - 2x.q never drops a true nearest neighbour."""
    rng = np.random.default_rng(5)
    keys = (rng.normal(size=(3000, 64)) * 1e3 + 5e3).astype(np.float32)  # large offset: cancellation-prone
    index = DescriptorIndex(Euclidean(), num_candidates=7, exclusion_keyframes=0, exclusion_seconds=0.0,
                            backend="numpy")
    for i, key in enumerate(keys):
        index.add(i, 0.0, desc(key))
    q = keys[42] + 1.0
    got = [c.match for c in index.query(10**6, 1.0, desc(q))]
    truth = np.argsort(np.linalg.norm(keys.astype(np.float64) - q, axis=1))[:7]
    assert got == truth.tolist()


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError):
        DescriptorIndex(Euclidean(), 10, 50, 30.0, backend="annoy")


def test_auto_falls_back_to_numpy_without_faiss(monkeypatch):
    import loopclosure.index as index_module
    from slam.errors import DependencyError

    monkeypatch.setattr(index_module, "_import_faiss", lambda: None)
    index = DescriptorIndex(Euclidean(), num_candidates=10, exclusion_keyframes=0, exclusion_seconds=0.0)
    assert index.backend == "numpy"
    for i in range(5):
        index.add(i, 0.0, desc(np.full(3, float(i))))
    assert index.query(10, 1.0, desc(np.full(3, 3.1)))[0].match == 3
    with pytest.raises(DependencyError):
        DescriptorIndex(Euclidean(), 10, 50, 30.0, backend="faiss")
