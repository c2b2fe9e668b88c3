"""Click a phase in a figure to move the 3D chain there.

viser 1.1 forwards no plotly events to Python. The closest mechanism with its public
API: an invisible same-origin iframe (``add_html``) whose script listens for
``plotly_click`` on every figure with a phase axis and types the clicked phase into the
figures panel's *Phase (3D view)* box, exactly as a user would; the usual GUI message
then moves the chain and the cursors. It depends on viser's DOM (a label and its number
box), so the browser test of the linked phase guards it.
"""

from __future__ import annotations

import html

PHASE_LABEL = "Phase (3D view)"

_SCRIPT = """
const P = window.parent, D = P.document;
function setPhase(x) {
  const label = [...D.querySelectorAll('label')].find(l => l.textContent.trim() === %(label)s);
  const row = label && label.closest('.mantine-Flex-root');
  const box = row && row.querySelector('input.mantine-NumberInput-input');
  if (!box) return;
  const set = Object.getOwnPropertyDescriptor(P.HTMLInputElement.prototype, 'value').set;
  set.call(box, (((x %% 1) + 1) %% 1).toFixed(3));
  box.dispatchEvent(new P.Event('input', {bubbles: true}));
}
function hook() {
  for (const gd of D.querySelectorAll('.js-plotly-plot')) {
    if (gd.__ciliaLinked || typeof gd.on !== 'function') continue;
    gd.__ciliaLinked = true;
    gd.on('plotly_click', ev => {
      const axis = ((gd.layout || {}).xaxis || {}).title || {};
      const p = ev && ev.points && ev.points[0];
      if (p && typeof p.x === 'number' && String(axis.text || '').startsWith('phase')) setPhase(p.x);
    });
  }
}
setInterval(hook, 700);
"""


def link_html() -> str:
    """The invisible iframe that carries the click-to-phase script."""
    script = _SCRIPT % {"label": repr(PHASE_LABEL)}
    doc = f"<script>{script}</script>"
    return f'<iframe title="phase link" style="display:none" srcdoc="{html.escape(doc, quote=True)}"></iframe>'
