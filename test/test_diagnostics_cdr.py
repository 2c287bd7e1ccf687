"""cdr_fast.diagnostic_array (writer.diagnostic_array_cdr): the bytes rosbags serialises for
writer.diagnostic_array_msg."""
from __future__ import annotations

from hypothesis import given, settings, strategies as st

from wimu_ros.bag import cdr_fast as cf
from wimu_ros.bag import writer as wr
from wimu_ros.core.constraint import JointDiagnostic

TEXT = st.text(st.characters(blacklist_categories=('Cs',), blacklist_characters='\x00'), max_size=40)
STATUS = st.builds(JointDiagnostic, st.integers(-128, 127), TEXT, TEXT,
                   st.lists(st.tuples(TEXT, TEXT), max_size=8).map(tuple))


@settings(max_examples=300, deadline=None)
@given(st.integers(-2 ** 31 * 10 ** 9, (2 ** 31 - 1) * 10 ** 9 + 999_999_999), st.lists(STATUS, max_size=4), TEXT)
def test_diagnostic_array_cdr_is_rosbags_serialisation(stamp, statuses, hardware_id):
    want = wr.typestore().serialize_cdr(wr.diagnostic_array_msg(stamp, statuses, hardware_id), wr.DIAGNOSTIC_ARRAY)
    got = cf.diagnostic_array(stamp, statuses, hardware_id)
    assert wr.diagnostic_array_cdr is cf.diagnostic_array  # one encoder (wimu process calls it so)
    assert got == bytes(want)
    msg = wr.typestore().deserialize_cdr(got, wr.DIAGNOSTIC_ARRAY)
    assert [(s.level, s.name, s.message, s.hardware_id, [(v.key, v.value) for v in s.values]) for s in msg.status] \
        == [(s.level, s.name, s.message, hardware_id, list(s.values)) for s in statuses]
    assert wr.stamp_ns(msg.header) == stamp
