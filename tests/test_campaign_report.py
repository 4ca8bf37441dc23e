"""Campaign pieces that need no graph: reference specs, loop analysis of a design, summary keys."""
import json

import pytest

from piezo_core.model_file import default_model_dict


def test_reference_specs_build_signals_of_the_right_length():
    from piezo_bringup.campaign import load_campaign_config, reference_spec
    from piezo_core.signals import make_signal
    cfg = load_campaign_config()
    for ref in cfg["references"]:
        spec = reference_spec(cfg, ref)
        sig = make_signal(dict(spec, sample_rate_hz=20000.0))
        measured = sig.n_samples - int(round((spec["duration_s"] - cfg["measure_s"]) * 20000))
        assert measured == 20000
        json.dumps(spec)


@pytest.mark.parametrize("name, label", [("sine_40hz", "sine 40 Hz"), ("multisine_10_50hz", "multisine 10\u201350 Hz"),
                                         ("raster_50hz", "raster 50 Hz"),
                                         ("sine_20hz_sine_50hz", "sine 20 Hz sine 50 Hz"), ("step_2um", "step 2um"),
                                         ("chz_1", "chz 1")])
def test_figures_label_each_campaign_reference_readably(name, label):
    from piezo_bringup.beyond import reference_label
    assert reference_label(name) == label


def test_analyse_design_reproduces_the_paper_without_notch():
    from piezo_bringup.report import analyse_design
    a = analyse_design(default_model_dict())
    assert a["continuous"]["without_notch"]["phase_margin_deg"] == pytest.approx(4.0, abs=0.5)
    assert a["continuous"]["without_notch"]["bandwidth_hz"] == pytest.approx(2.3, abs=0.1)
    assert a["discrete"]["without_notch"]["stable"] is False       # two samples of loop delay
    assert a["discrete"]["with_notch"]["stable"] is True


class _Tables:
    """Tables of an HTML document as lists of rows (header row first), via html.parser."""

    def __init__(self, html):
        from html.parser import HTMLParser
        self.tables = []
        outer = self

        class P(HTMLParser):
            def handle_starttag(self, tag, attrs):
                if tag == "table":
                    outer.tables.append([])
                elif tag == "tr":
                    outer.tables[-1].append([])
                elif tag in ("td", "th"):
                    outer.tables[-1][-1].append("")
                    self.cell = True

            def handle_endtag(self, tag):
                if tag in ("td", "th"):
                    self.cell = False

            def handle_data(self, data):
                if getattr(self, "cell", False):
                    outer.tables[-1][-1][-1] += data.strip()
        P().feed(html)


def markdown_tables(md):
    """The tables of a Markdown text as lists of rows (separator rows left out)."""
    tables, cur = [], None
    for line in md.split("\n"):
        if line.startswith("|"):
            if cur is None:
                cur = []
                tables.append(cur)
            if not set(line) <= set("|-: "):
                cur.append([c.strip().replace("**", "") for c in line.strip().strip("|").split("|")])
        else:
            cur = None
    return tables


def assert_html_tables_whole(html, md):
    got, want = _Tables(html).tables, markdown_tables(md)
    assert len(got) == len(want) >= 1
    for g, w in zip(got, want):
        assert g == w                       # the header and every row, in one table each


def test_html_report_renders_every_table_whole(tmp_path):
    import base64
    from piezo_bringup.report import write_html
    png = base64.b64decode("iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJ"
                           "RU5ErkJggg==")
    (tmp_path / "fig.png").write_bytes(png)
    md = "\n".join(["# Report", "Some text **bold**.", "| a | b |", "|---|---|", "| 1 | 2 |", "| 3 | 4 |",
                    "between", "| x | y | z |", "|---|---|---|", "| 5 | 6 | 7 |", "", "![](fig.png)"])
    html = open(write_html(str(tmp_path), md)).read()
    assert_html_tables_whole(html, md)
    assert "data:image/png;base64," in html and "fig.png" not in html and "<strong>bold</strong>" in html
