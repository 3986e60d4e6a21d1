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
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagReadError, match=r"cut\.mcap.*(corrupt|truncated|summary)"):
        list(Bag(cut).messages(["/topic"], time_base="log"))
    with pytest.raises(BagReadError, match="no such bag"):
        Bag(tmp_path / "nothing")
    folder = tmp_path / "bag"
    folder.mkdir()
    (folder / "metadata.yaml").write_text((ROSBAG2 / "wbag" / "metadata.yaml").read_text())
    with pytest.raises(BagReadError, match="listed files are missing"):
        Bag(folder)
