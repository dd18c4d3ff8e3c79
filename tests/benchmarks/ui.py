"""Benchmark: slider move to updated plot in the studio, through a real browser (headless Debian chromium).

Starts the studio in this process (the default profile's simulation compiled before timing), opens it in
chromium, and moves the "ratio" slider one step at a time with the keyboard (right, then left, so
every move changes the shift). Each move is timed in the page, from the keydown event to the first
animation frame in which the pixels of the "Force over knob travel" chart differ: the whole path of a
user's edit (websocket, validation, simulation of a 1 s shift, decimation, websocket, uPlot redraw).

Prints one JSON object: `slider_to_plot_ms` (median, p90, min, max over `--moves`), `simulate_ms_median`
(the server-side simulation alone, from the studio's results), the goal (300 ms) and whether the median
meets it, and the machine's load (a shared machine's numbers vary with it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import time

CHART = "Force over knob travel"
JS_SIGNATURE = """(title) => {
    const plot = [...document.querySelectorAll('.uplot')].find(p => p.querySelector('.u-title')?.textContent === title);
    const c = plot.querySelector('canvas');
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    let h = 0;
    for (let i = 0; i < d.length; i += 4) h = (h * 31 + d[i] + 7 * d[i + 1] + 13 * d[i + 2]) % 1000000007;
    return h;
}"""
JS_ARM = (
    """(title) => {
    const signature = """
    + JS_SIGNATURE
    + """;
    const before = signature(title);
    window.__sfKey = null;
    document.addEventListener('pointerdown', () => { window.__sfKey = performance.now(); }, {capture: true, once: true});
    window.__sfChanged = new Promise((resolve, reject) => {
        const start = performance.now();
        const check = () => {
            if (window.__sfKey !== null && signature(title) !== before) resolve(performance.now() - window.__sfKey);
            else if (performance.now() - start > 30000) reject(new Error('the chart did not change within 30 s'));
            else requestAnimationFrame(check);
        };
        requestAnimationFrame(check);
    });
}"""
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="fwd-midsize")
    ap.add_argument("--moves", type=int, default=20)
    ap.add_argument("--warm-moves", type=int, default=3, help="moves before timing starts (browser warm-up)")
    ap.add_argument("--debounce", type=float, default=None, help="the studio's debounce, s (default: its own)")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    from author.studio import Studio

    extra = {} if args.debounce is None else {"debounce_s": args.debounce}
    studio = Studio(port=0, start_profile=args.profile, warm_up=((args.profile, "robot"),), **extra)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=args.chromium,
                args=[
                    "--headless",
                    "--no-sandbox",
                    "--disable-gpu",
                    "--disable-background-networking",
                    "--no-first-run",
                ],
            )
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.set_default_timeout(300_000)
            known = studio.client_ids()
            page.goto(studio.url)
            session = studio.wait_session(known, 120.0)
            page.locator(".sf-metrics").wait_for()
            page.get_by_role("tab", name="Parameters", exact=True).click()
            row = page.locator("xpath=//label[normalize-space(.)='ratio']").first.locator(
                "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
            )
            track = row.locator(".mantine-Slider-root").bounding_box()
            latencies, simulated = [], []
            for i in range(args.warm_moves + args.moves):
                page.evaluate(JS_ARM, CHART)
                fraction = (6.35 - 3.0) / 7.0 if i % 2 == 0 else (6.0 - 3.0) / 7.0
                page.mouse.click(track["x"] + fraction * track["width"], track["y"] + 0.5 * track["height"])
                ms = page.evaluate("() => window.__sfChanged")
                deadline = time.monotonic() + 30.0
                while session.state.shown_revision != session.state.revision:  # the newest edit drawn
                    if time.monotonic() > deadline:
                        raise TimeoutError("the studio did not draw the newest edit within 30 s")
                    page.wait_for_timeout(10)
                if i >= args.warm_moves:
                    latencies.append(ms)
                    simulated.append(session.last_result().seconds * 1e3)
            browser.close()
    finally:
        studio.close()
    latencies.sort()
    median = statistics.median(latencies)
    print(
        json.dumps(
            {
                "profile": args.profile,
                "moves": len(latencies),
                "slider_to_plot_ms": {
                    "median": round(median, 1),
                    "p90": round(latencies[int(0.9 * (len(latencies) - 1))], 1),
                    "min": round(latencies[0], 1),
                    "max": round(latencies[-1], 1),
                },
                "simulate_ms_median": round(statistics.median(simulated), 1),
                "goal_ms": 300.0,
                "meets_goal": median < 300.0,
                "debounce_s": studio.debounce_s,
                "load_average_1min": round(os.getloadavg()[0], 2),
                "cpus": os.cpu_count(),
            }
        )
    )


if __name__ == "__main__":
    main()
