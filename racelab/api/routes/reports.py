"""/reports/{name}: generated HTML reports (self-contained files in the reports folder)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Path, status
from fastapi.responses import FileResponse

from racelab.api.deps import SettingsDep
from racelab.api.errors import READ_ERRORS, responses

router = APIRouter(prefix="/reports", tags=["reports"])


@router.get("/{name}", response_class=FileResponse,
            responses={200: {"content": {"text/html": {}}}, **READ_ERRORS, **responses(404)})
def read_report(settings: SettingsDep, name: str = Path(pattern=r"^[A-Za-z0-9_-]{1,64}$")) -> FileResponse:
    """The report `<reports>/<name>.html` (names only: no paths reach the file system)."""
    path = settings.reports_dir / f"{name}.html"
    if not path.is_file():
        available = sorted(p.stem for p in settings.reports_dir.glob("*.html")) if settings.reports_dir.is_dir() else []
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND,
                            detail=f"no report {name!r}; reports: {', '.join(available) or 'none yet'}")
    return FileResponse(path, media_type="text/html")
