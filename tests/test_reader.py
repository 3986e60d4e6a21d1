"""The bag reader on real rosbag2 recordings and on broken files."""

from pathlib import Path

import pytest

from conftest import FIXTURES
from fillsense.bags.reader import Bag, BagReadError

ROSBAG2 = FIXTURES / "rosbag2"


@pytest.mark.parametrize(
    "name, topic, count",
    [
        ("talker", "/topic", 10),
        ("talker/talker.mcap", "/topic", 10),
        ("cdr_test", "/test_topic", 3),
        ("wbag", "AAA", 804),
    ],
)
def test_real_rosbag2_bags_read(name: str, topic: str, count: int):
    bag = Bag(ROSBAG2 / name)
    assert bag.topics[topic].count == count
    msgs = list(bag.messages([topic], time_base="log"))
    assert len(msgs) == count
    assert all(t == log for _, t, log, _ in msgs)


def test_split_bag_reads_all_files_in_order():
    bag = Bag(ROSBAG2 / "wbag")
    assert [p.name for p in bag.files] == [f"wbag_{i}.mcap" for i in range(5)]
    total = sum(t.count for t in bag.topics.values())
    assert sum(1 for _ in bag.messages(list(bag.topics), time_base="log")) == total == 6074


def test_wrong_serialization_is_refused_naming_the_topic():
    bag = Bag(ROSBAG2 / "wrong_rmw_test")
    with pytest.raises(BagReadError, match=r"/array_topic is serialized as 'wrong_format'"):
        list(bag.messages(["/array_topic"]))


def test_missing_topic_names_what_the_bag_has():
    bag = Bag(ROSBAG2 / "talker")
    with pytest.raises(BagReadError, match=r"missing topic\(s\) \['/camera'\].*'/topic'"):
        list(bag.messages(["/camera"]))


def test_header_time_base_needs_a_header():
    with pytest.raises(BagReadError, match="no header.stamp; use time_base: log"):
        list(Bag(ROSBAG2 / "talker").messages(["/topic"]))


def test_truncated_and_missing_files_name_the_file(tmp_path: Path):
    data = (ROSBAG2 / "talker" / "talker.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # the messages, not the summary: all are read
    bag = Bag(cut)
    assert len(list(bag.messages(["/topic"], time_base="log"))) == 10
    assert bag.truncated[str(cut)]["lost_bytes"] > 0 and "truncated MCAP" in bag.damage()[0]
    cut.write_bytes(data[:400])  # inside the first message: nothing to read
    with pytest.raises(BagReadError, match=r"cut\.mcap.*truncated.*first complete chunk"):
        list(Bag(cut).messages(["/topic"], time_base="log"))
    with pytest.raises(BagReadError, match="no such bag"):
        Bag(tmp_path / "nothing")
    folder = tmp_path / "bag"
    folder.mkdir()
    (folder / "metadata.yaml").write_text((ROSBAG2 / "wbag" / "metadata.yaml").read_text())
    with pytest.raises(BagReadError, match="listed files are missing"):
        Bag(folder)


def test_fast_decoders_agree_with_the_generic_decoder(tiny_dataset: Path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from fillsense.bags.fastcdr import fast_decoder, peek_stamp

    rec = next((tiny_dataset / "recordings").iterdir())
    checked = set()
    with open(rec / f"{rec.name}_0.mcap", "rb") as f:
        generic = DecoderFactory()
        for schema, _, msg in make_reader(f).iter_messages():
            slow = generic.decoder_for("cdr", schema)(msg.data)
            stamp = slow.header.stamp.sec * 10**9 + slow.header.stamp.nanosec
            assert peek_stamp(msg.data) == stamp
            fast = fast_decoder(schema.name, schema.data.decode())
            if fast is None:
                continue
            quick = fast(msg.data)
            assert quick.header.stamp.nanosec == slow.header.stamp.nanosec
            if schema.name.endswith("JointState"):
                assert quick.name == list(slow.name)
                for field in ("position", "velocity", "effort"):
                    assert list(getattr(quick, field)) == list(getattr(slow, field))
            else:
                assert quick.length == slow.length
                assert [vars(s) for s in quick.data] == [
                    {k: getattr(s, k) for k in vars(q)}
                    for s, q in zip(slow.data, quick.data, strict=True)
                ]
            checked.add(schema.name)
    assert checked == {"sensor_msgs/msg/JointState", "sensor_pkg/msg/AllSensors"}


def test_fast_decoder_only_for_the_exact_schema():
    from fillsense.bags import MSGDEFS
    from fillsense.bags.fastcdr import fast_decoder

    text = MSGDEFS["sensor_msgs/msg/JointState"]
    commented = "# This is a message that holds data\n" + text.replace(
        "float64[] effort", "float64[] effort  # N m"
    )
    assert fast_decoder("sensor_msgs/msg/JointState", commented) is not None
    assert fast_decoder("sensor_msgs/msg/JointState", text + "uint8 extra\n") is None
    assert fast_decoder("std_msgs/msg/String", "string data\n") is None
