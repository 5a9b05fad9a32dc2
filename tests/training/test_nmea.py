"""NMEA AIS logs: a documented sentence decoded field by field, every real log excerpt read with
the counts tests/data/README.md gives, and damaged input counted, never fatal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from training.data.cleaning import CleaningConfig, clean
from training.data.readers import read_nmea, read_nmea_with_counts

#: tests/data/README.md: sentences, position reports (with a position), vessels.
LOGS = {
    "dma_ais_sample_2013-11-12_excerpt.txt.gz": (1_014, 1_014, 8),
    "dma_aislib_stream_example_excerpt.txt": (233, 139, 138),
    "dma_aislib_ais250_excerpt.txt": (26, 15, 13),
    "pyais_tag_blocks.nmea": (7, 5, 3),
    "pyais_mixed.txt": (15, 10, 8),
    "libais_typeexamples.nmea": (26, 3, None),
    "gpsd_ais-nmea_excerpt.log": (14, 11, 9),
    "gpsd_ais-18-27_excerpt.log": (56, 28, 14),
    "pyais_nmea_data_sample_excerpt.txt": (150, 122, 66),
}
#: Logs whose every position report carries its own time ($PGHP, tag block c:, USCG suffix).
TIMED = {
    "dma_ais_sample_2013-11-12_excerpt.txt.gz",
    "dma_aislib_stream_example_excerpt.txt",
    "pyais_tag_blocks.nmea",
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
def test_every_real_log_reads_with_the_documented_counts(ais_data: Path, name: str) -> None:
    frame, counts = read_nmea_with_counts(ais_data / name)
    sentences, positions, vessels = LOGS[name]
    assert counts.sentences == sentences
    with_position = frame.filter((pl.col("lat").abs() <= 90) & (pl.col("lon").abs() <= 180))
    assert with_position.height == positions
    if vessels is not None:
        assert with_position.get_column("mmsi").n_unique() == vessels
    assert counts.position_reports == frame.height
    assert (frame.get_column("t_s").null_count() == 0) == (name in TIMED)


def test_bad_checksums_and_undecodable_payloads_are_counted(ais_data: Path) -> None:
    _, ais250 = read_nmea_with_counts(ais_data / "dma_aislib_ais250_excerpt.txt")
    assert ais250.bad_checksum == 8
    _, pyais = read_nmea_with_counts(ais_data / "pyais_nmea_data_sample_excerpt.txt")
    assert pyais.undecodable == 23  # empty payloads (`!AIVDM,1,1,,B,,0*25`)
    assert pyais.incomplete_multipart == 5


def test_times_come_from_tag_blocks_uscg_suffixes_and_pghp_lines(tmp_path: Path) -> None:
    sentence = "!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C"
    path = tmp_path / "times.nmea"
    path.write_text(
        f"\\s:42809,c:1635731889*00\\{sentence}\n"
        f"{sentence},d-109,S2105,t050056.00,T56.13718694,r003669946,1325394060,1325394001\n"
        "$PGHP,1,2013,11,12,12,0,0,11,219,,2190067,1,62*26\n"
        f"{sentence}\n"
        f"{sentence}\n"
    )
    assert read_nmea(path).get_column("t_s").to_list() == [
        1_635_731_889,
        1_325_394_060,  # libais: the first epoch after the station
        1_384_257_600,  # 2013-11-12T12:00:00Z
        None,  # a $PGHP line times only the sentence right after it
    ]


def test_multipart_messages_join_and_broken_ones_are_counted(tmp_path: Path) -> None:
    # gpsd_ais-nmea.log: a type 5 in two sentences.
    part1 = "!AIVDM,2,1,9,B,55R3Vn82=ILTQ3KKS>1<D60Dq@E918U<F222221J1`?164vc03S1CCAD,0*2A"
    part2 = "!AIVDM,2,2,9,B,`88888888888880,2*76"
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


def test_a_real_log_cleans_with_its_sentinels_counted(ais_data: Path) -> None:
    raw = read_nmea(ais_data / "dma_aislib_stream_example_excerpt.txt")
    result = clean(raw, CleaningConfig(vessel_types=None))
    no_position = result.drops["position_not_available"] + result.drops["position_out_of_range"]
    assert result.drops["position_not_available"] > 0
    assert no_position == raw.height - LOGS["dma_aislib_stream_example_excerpt.txt"][1]
    assert sum(result.drops.values()) == raw.height - len(result.fixes)
    assert np.all(np.abs(result.fixes.lat) <= 90)
