"""A small vector PDF writer for the printed targets: filled paths, lines and text, in millimetres.

Pages are drawn in millimetres with y pointing down from the top-left corner of the page (as
images are), and written as PDF 1.4 with the page size exact to 1e-4 pt. Shapes stay vector
paths (the file and the memory used grow with the number of shapes, not with the board's area
or a resolution), and a drawing used on several pages (a board cut into tiles) is stored once
as a form XObject. Text uses the standard Helvetica font, which every PDF reader has (no
embedding; ASCII text). Reference: ISO 32000-1 (PDF 1.7), sections 7 (syntax) and 8 (graphics).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from kinematics.files import atomic_write

__all__ = ["PT_PER_MM", "Drawing", "PdfDocument"]

PT_PER_MM = 72.0 / 25.4


def _num(x: float) -> str:
    text = f"{x:.4f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def _text_escape(text: str) -> str:
    text = text.encode("ascii", "replace").decode("ascii")
    return text.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)")


class Drawing:
    """PDF drawing operators in millimetres (y down from the top of the page or form)."""

    def __init__(self):
        self._ops: list[str] = []

    @property
    def content(self) -> str:
        return "\n".join(self._ops)

    def grey(self, level: float) -> Drawing:
        """Fill and stroke colour: 0 black, 1 white."""
        self._ops.append(f"{_num(level)} g {_num(level)} G")
        return self

    def rects(self, rects: Iterable[tuple[float, float, float, float]]) -> Drawing:
        """Fill rectangles (x, y, width, height) as one path: abutting ones leave no seam."""
        parts = [f"{_num(x)} {_num(y)} {_num(w)} {_num(h)} re" for x, y, w, h in rects]
        if parts:
            self._ops.append("\n".join(parts) + "\nf")
        return self

    def lines(self, segments: Iterable[tuple[float, float, float, float]], width: float) -> Drawing:
        """Stroke line segments (x0, y0, x1, y1), `width` mm wide."""
        parts = [f"{_num(a)} {_num(b)} m {_num(c)} {_num(d)} l" for a, b, c, d in segments]
        if parts:
            self._ops.append(f"{_num(width)} w\n" + "\n".join(parts) + "\nS")
        return self

    def circle(self, x: float, y: float, r: float, *, fill: bool = True) -> Drawing:
        """A circle of radius `r` centred on (x, y), four Bezier arcs; filled or stroked."""
        k = 0.5522847498 * r
        self._ops.append(
            f"{_num(x + r)} {_num(y)} m "
            f"{_num(x + r)} {_num(y + k)} {_num(x + k)} {_num(y + r)} {_num(x)} {_num(y + r)} c "
            f"{_num(x - k)} {_num(y + r)} {_num(x - r)} {_num(y + k)} {_num(x - r)} {_num(y)} c "
            f"{_num(x - r)} {_num(y - k)} {_num(x - k)} {_num(y - r)} {_num(x)} {_num(y - r)} c "
            f"{_num(x + k)} {_num(y - r)} {_num(x + r)} {_num(y - k)} {_num(x + r)} {_num(y)} c "
            + ("f" if fill else "S"))
        return self

    def text(self, x: float, y: float, text: str, size_mm: float) -> Drawing:
        """Helvetica text with its baseline starting at (x, y); `size_mm` is the font size."""
        self._ops.append(f"BT /F1 1 Tf {_num(size_mm)} 0 0 {_num(-size_mm)} {_num(x)} {_num(y)} Tm "
                         f"({_text_escape(text)}) Tj ET")
        return self

    def form(self, name: str, x: float, y: float, *, clip: tuple[float, float, float, float] | None = None
             ) -> Drawing:
        """Draw the form `name` with its origin at (x, y), clipped to `clip` (x, y, w, h)."""
        ops = ["q"]
        if clip is not None:
            ops.append(f"{_num(clip[0])} {_num(clip[1])} {_num(clip[2])} {_num(clip[3])} re W n")
        ops.append(f"1 0 0 1 {_num(x)} {_num(y)} cm /{name} Do Q")
        self._ops.append(" ".join(ops))
        return self


def text_width(text: str, size_mm: float) -> float:
    """Approximate width (mm) of Helvetica `text`: 0.55 em per character (fits digits and
    lower case; capitals are a little wider)."""
    return 0.55 * size_mm * len(text)


class PdfDocument:
    """Pages and forms, written as one PDF file."""

    def __init__(self):
        self._pages: list[tuple[float, float, str]] = []
        self._forms: dict[str, tuple[float, float, str]] = {}

    def add_form(self, name: str, width_mm: float, height_mm: float, drawing: Drawing) -> None:
        """A drawing used by several pages (:meth:`Drawing.form`), stored once."""
        self._forms[name] = (width_mm, height_mm, drawing.content)

    def add_page(self, width_mm: float, height_mm: float, drawing: Drawing) -> None:
        self._pages.append((width_mm, height_mm, drawing.content))

    @property
    def n_pages(self) -> int:
        return len(self._pages)

    def tobytes(self) -> bytes:
        objects: list[bytes] = []

        def add(body: bytes) -> int:
            objects.append(body)
            return len(objects)

        def stream(dictionary: str, data: str) -> bytes:
            raw = data.encode("ascii")
            return f"<< {dictionary} /Length {len(raw)} >>\nstream\n".encode("ascii") + raw + b"\nendstream"

        catalog = add(b"")  # filled below
        pages = add(b"")
        font = add(b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica /Encoding /WinAnsiEncoding >>")
        # forms in mm with y down, like page content (the page's matrix applies to them)
        forms = {name: add(stream(f"/Type /XObject /Subtype /Form /BBox [0 0 {_num(w)} {_num(h)}] "
                                  f"/Resources << /Font << /F1 {font} 0 R >> >>", content))
                 for name, (w, h, content) in self._forms.items()}
        xobjects = " ".join(f"/{name} {ref} 0 R" for name, ref in forms.items())
        resources = f"<< /Font << /F1 {font} 0 R >>" + (f" /XObject << {xobjects} >>" if xobjects else "") + " >>"
        kids = []
        for w, h, content in self._pages:
            flip = f"{_num(PT_PER_MM)} 0 0 {_num(-PT_PER_MM)} 0 {_num(h * PT_PER_MM)} cm\n"
            body = add(stream("", "q\n" + flip + content + "\nQ"))
            kids.append(add(f"<< /Type /Page /Parent {pages} 0 R /MediaBox [0 0 {_num(w * PT_PER_MM)} "
                            f"{_num(h * PT_PER_MM)}] /Resources {resources} /Contents {body} 0 R >>"
                            .encode("ascii")))
        objects[catalog - 1] = f"<< /Type /Catalog /Pages {pages} 0 R >>".encode("ascii")
        objects[pages - 1] = (f"<< /Type /Pages /Kids [{' '.join(f'{k} 0 R' for k in kids)}] "
                              f"/Count {len(kids)} >>").encode("ascii")
        out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
        offsets = []
        for number, body in enumerate(objects, start=1):
            offsets.append(len(out))
            out += f"{number} 0 obj\n".encode("ascii") + body + b"\nendobj\n"
        xref = len(out)
        out += f"xref\n0 {len(objects) + 1}\n0000000000 65535 f \n".encode("ascii")
        out += b"".join(f"{o:010d} 00000 n \n".encode("ascii") for o in offsets)
        out += (f"trailer\n<< /Size {len(objects) + 1} /Root {catalog} 0 R >>\nstartxref\n{xref}\n%%EOF\n"
                .encode("ascii"))
        return bytes(out)

    def save(self, path) -> Path:
        """Write the file atomically."""
        data = self.tobytes()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
