"""NMEA AIS logs: a documented sentence decoded field by field, every real log read with the
counts ../shared/data/README.md gives, and damaged input counted, never fatal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from training.data.cleaning import CleaningConfig, clean
from training.data.readers import read_nmea, read_nmea_with_counts

#: ../shared/data/README.md: sentences, position reports (with a position), vessels.
LOGS = {
    "dma_ais_sample_2013-11-12.txt.gz": (26_146, 24_688, 1_438),
    "dma_aislib_stream_example.txt": (4_500, 2_965, 1_390),
    "dma_aislib_ais250.txt": (243, 198, 146),
    "aisdb_20211101.nm4.gz": (997, 915, 799),
    "noaadata_uscg_2006-07-15.ais": (985, 662, 640),
    "gpsd_ais-nmea.log": (183, 141, 30),
    "gpsd_ais-18-27.log": (276, 138, 33),
    "pyais_nmea_data_sample.txt": (898, 758, 163),
    "libais_typeexamples.nmea": (26, 3, None),
}
TIMED = {
    "dma_ais_sample_2013-11-12.txt.gz",
    "dma_aislib_stream_example.txt",
    "aisdb_20211101.nm4.gz",
    "noaadata_uscg_2006-07-15.ais",
    "libais_typeexamples.nmea",
}


def test_the_gpsd_documentation_example_decodes_to_its_published_fields(tmp_path: Path) -> None:
    path = tmp_path / "one.nmea"
    path.write_text("!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C\n")
    row = read_nmea(path).row(0, named=True)
    assert row["mmsi"] == 477553000 and row["nav_status"] == 5
    assert row["lat"] == pytest.approx(47.582833, abs=1e-6)
    assert row["lon"] == pytest.approx(-122.345833, abs=1e-6)
    assert row["sog_kn"] == 0.0 and row["cog_deg"] == 51.0 and row["heading_deg"] == 181.0
    assert row["t_s"] is None


@pytest.mark.parametrize("name", sorted(LOGS))
def test_every_real_log_reads_with_the_documented_counts(shared_data: Path, name: str) -> None:
    frame, counts = read_nmea_with_counts(shared_data / "nmea" / name)
    sentences, positions, vessels = LOGS[name]
    assert counts.sentences == sentences
    with_position = frame.filter((pl.col("lat").abs() <= 90) & (pl.col("lon").abs() <= 180))
    assert with_position.height == positions
    if vessels is not None:
        assert with_position.get_column("mmsi").n_unique() == vessels
    assert counts.position_reports == frame.height
    assert (frame.get_column("t_s").null_count() == 0) == (name in TIMED)


def test_bad_checksums_and_undecodable_payloads_are_counted(shared_data: Path) -> None:
    _, ais250 = read_nmea_with_counts(shared_data / "nmea" / "dma_aislib_ais250.txt")
    assert ais250.bad_checksum == 8
    _, pyais = read_nmea_with_counts(shared_data / "nmea" / "pyais_nmea_data_sample.txt")
    assert pyais.undecodable == 100


def test_times_come_from_tag_blocks_uscg_suffixes_and_pghp_lines(tmp_path: Path) -> None:
    sentence = "!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C"
    path = tmp_path / "times.nmea"
    path.write_text(
        f"\\s:42809,c:1635731889*00\\{sentence}\n"
        f"{sentence},r003669987,1152921693\n"
        "$PGHP,1,2013,11,12,12,0,0,11,219,,2190067,1,62*26\n"
        f"{sentence}\n"
        f"{sentence}\n"
    )
    assert read_nmea(path).get_column("t_s").to_list() == [
        1_635_731_889,
        1_152_921_693,
        1_384_257_600,  # 2013-11-12T12:00:00Z
        None,  # a $PGHP line times only the sentence right after it
    ]


def test_multipart_messages_join_and_broken_ones_are_counted(tmp_path: Path) -> None:
    part1 = "!AIVDM,2,1,4,B,53:JiN02>=7T?@Pc:20hmb0p4I<Td6222222221@I0L?A5p10G0QCR@j,0*56"
    part2 = "!AIVDM,2,2,4,B,@H8888888888880,2*2B"
    path = tmp_path / "multi.nmea"
    path.write_text(f"{part1}\n{part2}\n{part2}\n{part1}\n")
    _, counts = read_nmea_with_counts(path)
    assert counts.static_reports == 1  # the joined type 5
    assert counts.incomplete_multipart == 2  # a second part alone, a first part never finished


def test_garbage_never_stops_the_reader(tmp_path: Path) -> None:
    path = tmp_path / "junk.nmea"
    path.write_bytes(
        b"# comment\n\n$GPGSA,A,3,11,32*00\n!AIVDM,1,1,,A,,0*26\n!AIVDM,x,1,,A,15N,0*00\n"
        b"!AIVDM,1,1,,A,\xff\xfe,0*00\n\\s:1*00\\\n!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C\n"
    )
    frame, counts = read_nmea_with_counts(path)
    assert frame.height == 1
    assert counts.sentences == 4
    assert counts.lines == 8


def test_a_real_log_cleans_with_its_sentinels_counted(shared_data: Path) -> None:
    raw = read_nmea(shared_data / "nmea" / "dma_aislib_stream_example.txt")
    result = clean(raw, CleaningConfig(vessel_types=None))
    no_position = result.drops["position_not_available"] + result.drops["position_out_of_range"]
    assert result.drops["position_not_available"] > 0
    assert no_position == raw.height - LOGS["dma_aislib_stream_example.txt"][1]
    assert sum(result.drops.values()) == raw.height - len(result.fixes)
    assert np.all(np.abs(result.fixes.lat) <= 90)
