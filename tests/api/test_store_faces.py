"""colonies.face_ids encoding: round trip, order and range."""
import numpy as np
import pytest

from services.store.faces import decode_face_ids, encode_face_ids


def test_round_trip_sorts_and_deduplicates():
    ids = np.array([7, 3, 3, 100000, 0])
    out = decode_face_ids(encode_face_ids(ids))
    assert out.dtype == np.int64
    assert out.tolist() == [0, 3, 7, 100000]


def test_none_and_empty():
    assert encode_face_ids(None) is None and decode_face_ids(None) is None
    assert decode_face_ids(encode_face_ids([])).tolist() == []


def test_out_of_range_refused():
    with pytest.raises(ValueError, match="int32"):
        encode_face_ids([-1, 2])
    with pytest.raises(ValueError, match="int32"):
        encode_face_ids([2 ** 31])
