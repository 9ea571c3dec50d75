"""Accessibility checks of the browser tests: axe-core run on the page as a person sees it, and
the contrast of disabled buttons (axe leaves disabled controls out of its contrast rule).

- `assert_accessible(page, where)`: axe-core (`tests/axe/`, installed by `make axe`) is injected
  into the page and run on the whole document; any violation of impact "serious" or
  "critical" fails the test, each listed with its rule, its help text and the elements it
  names. `where` says which page or step it was, in the failure.
- `assert_disabled_buttons_readable(page, where)`: every visible disabled button's text has a
  contrast of at least 4.5:1 (WCAG AA for normal text) against the colour it is drawn on.

axe-core is injected as a same-origin script (`page.add_script_tag(url=...)`, the request
answered by the test with the file from `tests/axe/node_modules`): the pages' Content-Security-
Policy refuses inline scripts, and the check must run under the policy people get.
"""

from __future__ import annotations

from typing import Any

import pytest

from tests.conftest import PROJECT_ROOT

AXE_SCRIPT = PROJECT_ROOT / "tests" / "axe" / "node_modules" / "axe-core" / "axe.min.js"
AXE_PATH = "/__test-axe__/axe.min.js"
"""Where the page loads axe-core from: a path the service never serves, answered by the test."""
FAILING_IMPACTS = ("serious", "critical")
MIN_CONTRAST = 4.5

RUN_AXE = """async () => {
  const results = await axe.run(document, {resultTypes: ["violations"]});
  return results.violations.map((rule) => ({
    id: rule.id, impact: rule.impact, help: rule.help,
    nodes: rule.nodes.slice(0, 5).map((node) => node.target.join(" ") + ": " + node.failureSummary),
  }));
}"""

DISABLED_CONTRAST = """() => {
  const rgba = (text) => (text.match(/[\\d.]+/g) || []).map(Number).concat([1]).slice(0, 4);
  const channel = (value) => {
    const c = value / 255;
    return c <= 0.03928 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4;
  };
  const luminance = ([r, g, b]) => 0.2126 * channel(r) + 0.7152 * channel(g) + 0.0722 * channel(b);
  const over = ([r, g, b, a], [br, bg, bb]) =>
    [r * a + br * (1 - a), g * a + bg * (1 - a), b * a + bb * (1 - a)];
  // The colour an element is drawn on: its own background, else its nearest ancestor's.
  const backdrop = (element) => {
    const layers = [];
    for (let node = element; node; node = node.parentElement) {
      const colour = rgba(getComputedStyle(node).backgroundColor);
      if (colour[3] > 0) layers.push(colour);
      if (colour[3] >= 1) break;
    }
    return layers.reverse().reduce((below, layer) => over(layer, below), [255, 255, 255]);
  };
  const opacity = (element) => {
    let value = 1;
    for (let node = element; node; node = node.parentElement) {
      value *= Number(getComputedStyle(node).opacity);
    }
    return value;
  };
  return [...document.querySelectorAll("button:disabled")]
    .filter((button) => button.offsetParent !== null && button.textContent.trim())
    .map((button) => {
      const back = backdrop(button);
      const fade = opacity(button);
      const ink = over(rgba(getComputedStyle(button).color), back);
      // A faded button is its colours mixed with the page's behind it (taken as white).
      const shown = (colour) => over([...colour, fade], [255, 255, 255]);
      const [light, dark] = [luminance(shown(ink)), luminance(shown(back))].sort((a, b) => b - a);
      const name = button.id || button.textContent.trim();
      return {button: name, ratio: (light + 0.05) / (dark + 0.05)};
    });
}"""


def inject_axe(page: Any) -> None:
    """axe-core into `page` (once per document): a clear failure when it is not installed."""
    if not AXE_SCRIPT.exists():
        pytest.fail(
            f"axe-core is missing ({AXE_SCRIPT}): the accessibility checks need it; `make axe` "
            "installs it (npm ci in tests/axe), and `make test` runs that first.",
            pytrace=False,
        )
    if page.evaluate("() => typeof window.axe") == "object":
        return
    origin = page.evaluate("() => location.origin")
    if not getattr(page, "_axe_routed", False):
        page.route(f"**{AXE_PATH}", lambda route: route.fulfill(path=str(AXE_SCRIPT)))
        page._axe_routed = True
    page.add_script_tag(url=f"{origin}{AXE_PATH}")


def axe_violations(page: Any) -> list[dict[str, Any]]:
    """axe-core's violations on `page` as it is now, every impact."""
    inject_axe(page)
    violations: list[dict[str, Any]] = page.evaluate(RUN_AXE)
    return violations


def assert_accessible(page: Any, where: str) -> None:
    """No serious or critical axe-core violation on `page` now, nor a disabled button too faint
    to read."""
    failing = [rule for rule in axe_violations(page) if rule["impact"] in FAILING_IMPACTS]
    lines = [
        f"- {rule['id']} ({rule['impact']}): {rule['help']}\n    " + "\n    ".join(rule["nodes"])
        for rule in failing
    ]
    assert not failing, f"accessibility violations on {where} ({page.url}):\n" + "\n".join(lines)
    assert_disabled_buttons_readable(page, where)


def assert_disabled_buttons_readable(page: Any, where: str) -> None:
    """Every visible disabled button on `page` has a text contrast of at least 4.5:1."""
    faint = [entry for entry in page.evaluate(DISABLED_CONTRAST) if entry["ratio"] < MIN_CONTRAST]
    assert not faint, f"disabled buttons under {MIN_CONTRAST}:1 contrast on {where}: {faint}"
