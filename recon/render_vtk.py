"""Lit pictures of surfaces rendered offscreen by VTK (EGL or OSMesa; no display needed).

:func:`render_surfaces_png` draws one or more triangle meshes with Phong shading, a key and a
fill light, from one or more viewpoints side by side, into a PNG. Large meshes (a million
faces) render in a second, unlike a matplotlib 3-D plot (:mod:`recon.render`), which draws
every triangle as a patch.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["render_surfaces_png"]


def _polydata(vertices, faces):
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(v, deep=True))
    cells = vtkCellArray()
    offsets = np.arange(0, 3 * len(f) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True), numpy_to_vtkIdTypeArray(f.reshape(-1), deep=True))
    pd = vtkPolyData()
    pd.SetPoints(pts)
    pd.SetPolys(cells)
    return pd


def _nice_length(x: float) -> float:
    """The largest 1, 2 or 5 times a power of ten not above ``x`` (> 0)."""
    e = np.floor(np.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * 10 ** e <= x:
            return float(m * 10 ** e)
    return float(10 ** e)


def _scale_bar(ren, length_px: float, label: str, x0: int = 20, y0: int = 20):
    """A black bar of ``length_px`` pixels with its label, at the viewport's bottom left."""
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
    from vtkmodules.vtkRenderingCore import vtkActor2D, vtkPolyDataMapper2D, vtkTextActor

    pts = vtkPoints()
    for x, y in ((x0, y0), (x0 + length_px, y0), (x0, y0 - 5), (x0, y0 + 5),
                 (x0 + length_px, y0 - 5), (x0 + length_px, y0 + 5)):
        pts.InsertNextPoint(float(x), float(y), 0.0)
    lines = vtkCellArray()
    for a, b in ((0, 1), (2, 3), (4, 5)):
        lines.InsertNextCell(2)
        lines.InsertCellPoint(a)
        lines.InsertCellPoint(b)
    pd = vtkPolyData()
    pd.SetPoints(pts)
    pd.SetLines(lines)
    m = vtkPolyDataMapper2D()
    m.SetInputData(pd)
    bar = vtkActor2D()
    bar.SetMapper(m)
    bar.GetProperty().SetColor(0.05, 0.05, 0.05)
    bar.GetProperty().SetLineWidth(3)
    ren.AddViewProp(bar)
    t = vtkTextActor()
    t.SetInput(label)
    t.GetTextProperty().SetFontSize(16)
    t.GetTextProperty().SetColor(0.05, 0.05, 0.05)
    t.SetPosition(float(x0), float(y0 + 9))      # viewport coordinates (the bar's too)
    ren.AddViewProp(t)


def render_surfaces_png(layers, path, *, title: str = "", views=((90.0, 0.0), (15.0, -30.0)),
                        size_px=(1400, 700), scale_bar: bool = True) -> Path:
    """Render triangle meshes to a PNG, lit, headless.

    Parameters
    ----------
    layers : list of dict
        Each ``{"vertices": (n, 3) float mm, "faces": (t, 3) int, "color": (r, g, b) in 0..1,
        "opacity": float}`` (colour and opacity optional).
    path : str or Path
        The PNG written (atomically).
    title : str
        Drawn in the top-left corner.
    views : sequence of (elevation_deg, azimuth_deg)
        One viewport per view, side by side (camera around the union's centre; azimuth 0
        looks along +y of the LPS frame, i.e. from the front of the patient).
    size_px : (int, int)
        Width and height of the picture.
    scale_bar : bool
        A bar of a round length in mm in each view (the views are parallel projections, so the
        bar holds everywhere in the picture).

    Returns
    -------
    Path
    """
    from vtkmodules.vtkCommonCore import vtkObject
    from vtkmodules.vtkFiltersCore import vtkPolyDataNormals
    from vtkmodules.vtkIOImage import vtkPNGWriter
    from vtkmodules.vtkRenderingCore import (vtkActor, vtkLight, vtkPolyDataMapper, vtkRenderer,
                                             vtkRenderWindow, vtkTextActor, vtkWindowToImageFilter)
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL back end)
    import vtkmodules.vtkRenderingFreeType  # noqa: F401  (text)

    shown = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()
    try:
        win = vtkRenderWindow()
        win.SetOffScreenRendering(1)
        win.SetSize(int(size_px[0]), int(size_px[1]))
        allv = np.concatenate([np.asarray(L["vertices"], float) for L in layers])
        ctr = 0.5 * (allv.min(axis=0) + allv.max(axis=0))
        radius = 0.5 * float(np.linalg.norm(allv.max(axis=0) - allv.min(axis=0)))
        actors = []
        for L in layers:
            nrm = vtkPolyDataNormals()
            nrm.SetInputData(_polydata(L["vertices"], L["faces"]))
            nrm.SplittingOff()
            nrm.ConsistencyOn()
            nrm.AutoOrientNormalsOff()
            mapper = vtkPolyDataMapper()
            mapper.SetInputConnection(nrm.GetOutputPort())
            a = vtkActor()
            a.SetMapper(mapper)
            pr = a.GetProperty()
            pr.SetColor(*L.get("color", (0.85, 0.25, 0.22)))
            pr.SetOpacity(float(L.get("opacity", 1.0)))
            pr.SetAmbient(0.15)
            pr.SetDiffuse(0.75)
            pr.SetSpecular(0.3)
            pr.SetSpecularPower(30)
            pr.BackfaceCullingOff()
            actors.append(a)
        n = len(views)
        for k, (elev, azim) in enumerate(views):
            ren = vtkRenderer()
            ren.SetViewport(k / n, 0.0, (k + 1) / n, 1.0)
            ren.SetBackground(1.0, 1.0, 1.0)
            ren.SetUseDepthPeeling(0)
            for a in actors:
                ren.AddActor(a)
            e, z = np.radians(elev), np.radians(azim)
            # LPS: patient superior is +z; look from -y (anterior) at azimuth 0
            d = np.array([np.sin(z) * np.cos(e), -np.cos(z) * np.cos(e), np.sin(e)])
            cam = ren.GetActiveCamera()
            cam.SetFocalPoint(*ctr)
            cam.SetPosition(*(ctr + d * 4.0 * max(radius, 1e-3)))
            cam.SetViewUp(0.0, 0.0, 1.0) if abs(d[2]) < 0.95 else cam.SetViewUp(0.0, 1.0, 0.0)
            cam.ParallelProjectionOn()
            half_h = 1.1 * max(radius, 1e-3)          # mm from the view's centre to its top
            w_px, h_px = int(size_px[0]) / n, int(size_px[1])
            half_h = max(half_h, 1.1 * max(radius, 1e-3) * h_px / w_px)   # the union fits the width too
            cam.SetParallelScale(half_h)
            ren.ResetCameraClippingRange()
            if scale_bar:
                px_per_mm = 0.5 * h_px / half_h
                L = _nice_length(0.25 * w_px / px_per_mm)
                _scale_bar(ren, L * px_per_mm, f"{L:g} mm")
            ren.RemoveAllLights()
            for pos, inten in ((d + np.array([0.3, 0.0, 0.5]), 0.9), (-d + np.array([0.0, 0.0, 0.3]), 0.35)):
                li = vtkLight()
                li.SetLightTypeToSceneLight()
                li.SetPosition(*(ctr + pos * 10.0 * max(radius, 1e-3)))
                li.SetFocalPoint(*ctr)
                li.SetIntensity(inten)
                ren.AddLight(li)
            if k == 0 and title:
                t = vtkTextActor()
                t.SetInput(title)
                t.GetTextProperty().SetFontSize(18)
                t.GetTextProperty().SetColor(0.1, 0.1, 0.1)
                t.SetDisplayPosition(10, int(size_px[1]) - 30)
                ren.AddViewProp(t)
            win.AddRenderer(ren)
        win.Render()
        grab = vtkWindowToImageFilter()
        grab.SetInput(win)
        grab.ReadFrontBufferOff()
        grab.Update()
        path = Path(path)
        tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
        w = vtkPNGWriter()
        w.SetFileName(str(tmp))
        w.SetInputConnection(grab.GetOutputPort())
        w.Write()
        win.Finalize()
    finally:
        vtkObject.SetGlobalWarningDisplay(shown)
    os.replace(tmp, path)
    return path
