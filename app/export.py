"""Downloads: the fit as one tidy CSV table, and one beat as a standalone HTML page."""

from __future__ import annotations

import io
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd
import viser
from viser import _messages

from .scene import CAMERA_LOOK_AT, CAMERA_POSITION, ChainScene

EXPORT_FRAMES = 60
"""Frames recorded per beat in the HTML export."""

_PER_PHASE = ("phi_smooth", "phi_sim", "psi_smooth", "q_rel", "q_model", "residual")
_PER_INTERVAL = ("c", "psi0")


def fit_csv(result: Any) -> bytes:
    """All arrays of a fit in long form: ``quantity, rod, phase, value``; settings as ``#`` lines.

    One table holds quantities sampled on different grids (G phases, L intervals, one
    value per rod) without padding; spreadsheets and pandas pivot it back easily.
    """
    out = io.StringIO()
    out.write("# Cilia Beat Lab fit; read with pandas.read_csv(path, comment='#')\n")
    for key, value in dict(result.params).items():
        out.write(f"# {key}: {value}\n")
    unit = getattr(result, "time_unit", "s")  # "frames" when no fps was known: not seconds
    out.write(f"# period{'_s' if unit == 's' else ''}: {float(result.period):.10g}\n")
    out.write(f"# time_unit: {unit}\n# ok: {getattr(result, 'ok', True)}\n")
    for p in getattr(result, "problems", []):
        out.write(f"# problem: {p.kind}: {p.message}\n")
    t = np.asarray(result.t, float)
    blocks = []
    for name in _PER_PHASE:
        arr = np.asarray(getattr(result, name), float)
        blocks.append(_block(name, np.broadcast_to(t[:, None], arr.shape), arr))
    for name in _PER_INTERVAL:
        arr = np.asarray(getattr(result, name), float)
        starts = np.arange(arr.shape[0]) / arr.shape[0]
        blocks.append(_block(name, np.broadcast_to(starts[:, None], arr.shape), arr))
    k = np.asarray(result.K, float)
    blocks.append(pd.DataFrame({"quantity": "K", "rod": np.arange(1, k.size + 1), "phase": "", "value": k}))
    pd.concat(blocks, ignore_index=True).to_csv(out, index=False, float_format="%.10g", lineterminator="\n")
    return out.getvalue().encode()


def _block(name: str, phase: np.ndarray, values: np.ndarray) -> pd.DataFrame:
    """One quantity in long form; phases at 6 significant digits, values (float_format) at 10."""
    rods = np.broadcast_to(np.arange(1, values.shape[1] + 1)[None, :], values.shape)
    return pd.DataFrame({"quantity": name, "rod": rods.ravel(), "phase": np.char.mod("%.6g", phase.ravel()),
                         "value": values.ravel()})


def record_beat_html(
    client: viser.ClientHandle,
    scene: ChainScene,
    draw_frame: Callable[[float], None],
    seconds: float,
    *,
    frames: int = EXPORT_FRAMES,
) -> str:
    """Replay one beat of ``client``'s scene into viser's serializer; return HTML.

    ``draw_frame(phase)`` draws the chains at a phase; ``seconds`` is one beat's
    duration in the page. viser 1.1 offers a scene serializer on the server only,
    which would record the *shared* scene; this tab's chains live in its client
    scope, so the recorder is attached to the client's own connection
    (``_websock_connection``, hence the viser pin in pyproject), the scene is
    re-emitted once and the beat is drawn frame by frame with sleeps in between.
    """
    conn = client._websock_connection  # noqa: SLF001 -- no public per-client recorder
    serializer = conn.get_message_serializer(filter=lambda message: message.include_in_scene_serialization)
    try:
        # The page opens with the app's start view.
        conn.queue_message(_messages.SetCameraPositionMessage(CAMERA_POSITION, initial=True))
        conn.queue_message(_messages.SetCameraLookAtMessage(CAMERA_LOOK_AT, initial=True))
        scene.rebuild()
        for k in range(frames):
            draw_frame(k / frames)
            serializer.insert_sleep(seconds / frames)
    except BaseException:
        serializer.serialize()  # detaches the recorder
        raise
    return serializer.as_html()
