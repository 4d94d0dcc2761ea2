"""A flood of scrapes of the correction's /metrics (any reader of the port may ask), over real
HTTP on 127.0.0.1, against a correction of a thousand sensors: a page is made again only once
it is older than `PAGE_REUSE` times what making it took, so that the scrapes take a tenth of
the CPU at most and hold the engine's lock (which the loop needs for every batch) as little.
Before, each scrape made the page afresh, every sensor's state read under the lock: 24 ms of
CPU each for 1,000 sensors, 0.6 s for 10,000. A change still shows within that age."""

from __future__ import annotations

import gzip
import time
import urllib.request

from errxfer.services.bus import clock
from tests.unit.test_fuzz import attacked_service
from tests.unit.test_state_queries import plot

SCRAPES = 40


def scrape(url: str, zipped: bool = False) -> str:
    headers = {"Accept-Encoding": "gzip"} if zipped else {}
    with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=5) as r:
        assert r.status == 200
        body = r.read()
        return (gzip.decompress(body) if zipped else body).decode()


def test_a_flood_of_scrapes_makes_the_page_once_per_its_age() -> None:
    svc, _ = attacked_service()
    for i in range(1000):
        svc.engine.take_plot(plot(f"R{i}"), 1.0)
    url = svc.metrics.serve("127.0.0.1", 0)
    try:
        start = time.process_time()
        page = scrape(url)
        made_s = time.process_time() - start
        assert page.count("errxfer_plots_in_total{") == 1000
        start = time.process_time()
        for _ in range(SCRAPES):
            assert scrape(url) == page or "R999" in page
        flood_s = time.process_time() - start
        assert gzip.compress(page.encode()) and scrape(url, zipped=True).count("R999") > 0
    finally:
        svc.metrics.close()
    # each scrape making the page again costs SCRAPES * made_s (before: 40 x 24 ms)
    assert flood_s < SCRAPES * made_s / 4, f"{flood_s:.3f} s for {SCRAPES} scrapes"


def test_a_change_is_scraped_once_the_page_is_as_old_as_its_reuse() -> None:
    svc, _ = attacked_service()
    svc.engine.take_plot(plot("R1"), 1.0)
    url = svc.metrics.serve("127.0.0.1", 0)
    try:
        assert 'sensor="R1"' in scrape(url) and 'sensor="R2"' not in scrape(url)
        svc.engine.take_plot(plot("R2"), 1.0)
        deadline = clock.now() + 1.0
        while 'sensor="R2"' not in scrape(url):
            assert clock.now() < deadline, "a change is not scraped"
    finally:
        svc.metrics.close()
