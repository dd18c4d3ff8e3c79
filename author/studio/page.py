"""What the studio adds to viser's page in each browser: keys stay with the GUI, the 3D view stays clear.

- **Keys.** viser's camera controls listen for the arrow keys and W A S D Q E on `document` and skip only
  text inputs, so an arrow key on a focused slider thumb (a `div` with `role=slider`), a tab or a button
  moved the control *and* turned the camera. The page script stops such a key event at `<body>`: the
  control has handled it by then (React listens on its root inside `<body>`), the camera never sees it.
  A key pressed with nothing focused (`<body>`, after a click on the 3D view) still moves the camera.
- **Software rendering.** A browser without a GPU makes viser show a "Software WebGL rendering
  detected" notification that never closes, over the top left of the 3D view (and the plot panel's
  tabs). The page script closes it and writes the same title and message into a note at the top of the
  control panel (`RENDER_NOTE_HTML`): one line, the title, that opens to the message; it covers nothing.

`install(client)` sends both to one client: the note as a GUI element where the client's GUI is being
built, the script as a viser `RunJavascriptMessage` (viser's own way to run code on a client; it has no
public method for it, so this uses the client's message queue, as viser's Plotly support does).
"""

from __future__ import annotations

import json
import logging

import viser

log = logging.getLogger(__name__)

RENDER_NOTE_HTML = (
    '<div class="sf-render-note" hidden style="font-size: 0.78em; line-height: 1.35; color: #5c3c00;'
    " background: #fff4e6; border-left: 3px solid #fd7e14; padding: 0.3em 0.6em; margin: 0 0.5em 0.4em;"
    '"></div>'
)
"""The control-panel note that receives the software-rendering notice (hidden until there is one)."""

SOFTWARE_NOTICE_TITLE = "Software WebGL rendering detected"
"""The title of viser's notification (`client/src/BrowserWarning.tsx`) that the note replaces."""

PAGE_SCRIPT = """
(() => {
  if (window.__shiftfeelStudioPage) return;  // once per page, however often it is sent
  window.__shiftfeelStudioPage = true;

  // The keys viser's CameraControls.tsx moves the camera with (event.code).
  const CAMERA_KEYS = new Set(["KeyW", "KeyA", "KeyS", "KeyD", "KeyQ", "KeyE",
                               "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"]);
  // viser listens on document in the bubble phase; <body> is the last stop before it. Keyup is left
  // alone so that a key held down before the focus moved is still released for the camera.
  document.body.addEventListener("keydown", (event) => {
    if (!CAMERA_KEYS.has(event.code)) return;
    const target = event.target;
    if (!(target instanceof Element)) return;
    if (target === document.body || target === document.documentElement || target.closest("canvas")) return;
    event.stopPropagation();
  });

  const TITLE = %(title)s;
  let notice = null;  // {title, message} of the software-rendering notification once seen
  const place = () => {
    for (const root of document.querySelectorAll(".mantine-Notification-root:not([data-sf-moved])")) {
      const title = root.querySelector(".mantine-Notification-title");
      if (title === null || title.textContent.trim() !== TITLE) continue;
      const message = root.querySelector(".mantine-Notification-description");
      notice = {title: title.textContent.trim(), message: message ? message.textContent.trim() : ""};
      root.setAttribute("data-sf-moved", "");
      const close = root.querySelector(".mantine-Notification-closeButton") || root.querySelector("button");
      if (close !== null) close.click();
      else root.style.display = "none";
    }
    if (notice === null) return;
    for (const note of document.querySelectorAll(".sf-render-note[hidden]")) {
      // One line (the title) that opens to viser's whole message.
      const details = document.createElement("details");
      const summary = document.createElement("summary");
      summary.textContent = "3D view: " + notice.title;
      summary.style.cursor = "pointer";
      details.append(summary, notice.message);
      note.replaceChildren(details);
      note.hidden = false;
    }
  };
  // The notification shows when viser's page mounts, the note when the GUI arrives; either may come
  // first, and a note re-rendered by React comes back hidden, so every DOM change is checked (cheap:
  // two selector queries).
  new MutationObserver(place).observe(document.body, {childList: true, subtree: true});
  place();
})();
"""


def page_script() -> str:
    """The JavaScript the studio runs in every page (see the module's docstring)."""
    return PAGE_SCRIPT % {"title": json.dumps(SOFTWARE_NOTICE_TITLE)}


def install(client: viser.ClientHandle) -> viser.GuiHtmlHandle:
    """Add the render note at the current place of `client`'s GUI and run the page script there.

    A viser whose internals moved leaves the page as viser draws it (logged), not the client without a GUI.
    """
    note = client.gui.add_html(RENDER_NOTE_HTML)
    try:
        from viser import _messages

        message = _messages.RunJavascriptMessage(source=page_script())
        client._websock_connection.queue_message(message)
    except (ImportError, AttributeError) as e:
        log.warning("studio page script not sent (this viser has no %s): arrow keys on controls move the camera", e)
    return note
