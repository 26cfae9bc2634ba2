"""Round 2m's speaker shares and rows, without the corpora."""

import learning_curve as round2m


def test_a_smaller_share_s_speakers_are_inside_every_larger_one_s():
    speakers = [f"speaker{i}" for i in range(40)] * 3  # repeated, as clips repeat them
    kept = [round2m.kept_speakers(speakers, share) for share in round2m.SHARES]
    assert [len(k) for k in kept] == [10, 20, 30, 40]
    assert all(a < b for a, b in zip(kept[:-1], kept[1:], strict=True))


def test_the_full_share_at_the_shipped_offset_is_the_reference_and_leads():
    names = round2m.names()
    assert names[0] == round2m.REFERENCE == "share1.0|1.5"
    assert len(names) == len(set(names)) == len(round2m.SHARES) * len(round2m.OFFSETS)
