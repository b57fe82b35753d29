"""Pictures for the page: base64 images, matplotlib figures, tiles, title bands, depth bands."""

from __future__ import annotations

import base64
import html
import io

import cv2
import numpy as np


def b64(data: bytes, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def img_tag(bgr: np.ndarray, alt: str, *, jpeg: bool = True, width: str | None = None) -> str:
    ext, mime, params = ((".jpg", "image/jpeg", [cv2.IMWRITE_JPEG_QUALITY, 88]) if jpeg
                         else (".png", "image/png", []))
    ok, buf = cv2.imencode(ext, bgr, params)
    if not ok:
        raise RuntimeError("cannot encode a picture")
    style = f' style="width:{width}"' if width else ""
    return f'<img alt="{html.escape(alt)}" src="{b64(buf.tobytes(), mime)}"{style}>'


def figure(**kw):
    """A matplotlib figure that needs no GUI backend (nor pyplot's global state)."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def fig_tag(fig, alt: str) -> str:
    bio = io.BytesIO()
    fig.savefig(bio, format="png", dpi=90, bbox_inches="tight")
    return f'<img alt="{html.escape(alt)}" src="{b64(bio.getvalue(), "image/png")}">'


def gray_bgr(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    return cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()


def labelled(pic: np.ndarray, text: str, band: int = 26) -> np.ndarray:
    """The picture with a white title band on top."""
    out = np.full((pic.shape[0] + band, pic.shape[1], 3), 255, np.uint8)
    out[band:] = pic
    scale = 0.5 if pic.shape[1] >= 260 else 0.4
    cv2.putText(out, text, (4, band - 8), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def grid(tiles: list[np.ndarray], ncols: int, gap: int = 8) -> np.ndarray:
    """Tiles (same size) in a grid on white."""
    h, w = tiles[0].shape[:2]
    nrows = -(-len(tiles) // ncols)
    out = np.full((nrows * h + (nrows - 1) * gap, ncols * w + (ncols - 1) * gap, 3), 255, np.uint8)
    for n, t in enumerate(tiles):
        r, c = divmod(n, ncols)
        out[r * (h + gap):r * (h + gap) + t.shape[0], c * (w + gap):c * (w + gap) + t.shape[1]] = t
    return out


def crop_rows(rows_list: list[np.ndarray | None], h: int, margin: int = 60) -> tuple[int, int]:
    """A depth band (v0, v1) px holding every finite row of the curves, with a margin."""
    finite = [r[np.isfinite(r)] for r in rows_list if r is not None and np.isfinite(r).any()]
    if not finite:
        return 0, h
    allr = np.concatenate(finite)
    return max(0, int(allr.min()) - margin), min(h, int(allr.max()) + margin)


def fig_block(desc: str, body: str, notes: list[str] | None = None) -> str:
    return (f"<p>{html.escape(desc)}</p>{body}"
            + "".join(f"<p class='note'>{html.escape(n)}</p>" for n in notes or []))
