"""``directfusion target``: printable boards through the CLI."""

import xml.etree.ElementTree as ET


def test_target_svg_and_pdf(cli, tmp_path):
    r = cli("target", "checkerboard-9x6-25mm", "-o", tmp_path / "b.svg")
    assert r.code == 0, r.stderr
    root = ET.fromstring((tmp_path / "b.svg").read_text())
    assert root.get("width") == "297mm" and "square mm" in r.stdout
    r = cli("target", "7x10@0.025", "--paper", "A3", "-o", tmp_path / "b.pdf")
    assert r.code == 0 and (tmp_path / "b.pdf").read_bytes().startswith(b"%PDF")


def test_target_errors(cli, tmp_path):
    r = cli("target", "7x10@0.025", "-o", tmp_path / "b.svg")
    assert r.code == 1 and r.stderr.startswith("error:") and "does not fit on A4" in r.stderr
    assert not (tmp_path / "b.svg").exists()
    r = cli("target", "9x6@0.02", "-o", tmp_path / "b.png")
    assert r.code == 1 and "must end in .svg or .pdf" in r.stderr
