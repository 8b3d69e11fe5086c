"""3D Slicer scripted module LungFEReg: lung strain from EE/EI segmentations by FE fitting.

A thin adapter between MRML nodes and the LungFERegLib library: the widget collects inputs, the
logic turns nodes into numpy masks on the reference grid, calls ``LungFERegLib.pipeline.register``
(the only place that knows the stages) and turns the result into new nodes. Every RAS<->LPS
conversion happens in ``LungFERegLib.slicer_adapter`` (unit-tested with pytest, no Slicer needed).

Module-level imports are limited to what Slicer bundles (numpy, vtk, qt, ctk, slicer), and
LungFERegLib is imported on first use (it costs SimpleITK and SciPy, not to be paid at every
Slicer start); the FE stages (scikit-fem, pyamg, ...) are imported inside the logic, after the
dependencies were checked.
"""

import contextlib
import enum
import importlib
import importlib.util
import logging
import os
import pathlib
import sys
from typing import Annotated, Callable, Optional

import ctk
import numpy as np
import qt
import vtk

import slicer
from slicer import (vtkMRMLLabelMapVolumeNode, vtkMRMLMarkupsFiducialNode, vtkMRMLScalarVolumeNode,
                    vtkMRMLSegmentationNode, vtkMRMLTransformNode)
from slicer.i18n import tr as _
from slicer.i18n import translate
from slicer.parameterNodeWrapper import WithinRange, parameterNodeWrapper
from slicer.ScriptedLoadableModule import (ScriptedLoadableModule, ScriptedLoadableModuleLogic,
                                           ScriptedLoadableModuleTest, ScriptedLoadableModuleWidget)
from slicer.util import VTKObservationMixin


def _ensureLibraryOnPath() -> None:
    """Make ``import LungFERegLib`` work when the module runs from a source checkout
    (module path <repo>/LungFEReg, library at <repo>/LungFERegLib); an installed extension has
    the library beside this file already."""
    here = os.path.dirname(os.path.abspath(__file__))
    for folder in (here, os.path.dirname(here)):
        if os.path.isfile(os.path.join(folder, "LungFERegLib", "__init__.py")):
            if folder not in sys.path:
                sys.path.insert(0, folder)
            return


_ensureLibraryOnPath()


class _LazyModule:
    """A LungFERegLib module imported on first attribute access (not at Slicer start-up)."""

    def __init__(self, name: str) -> None:
        self._name = name

    def __getattr__(self, attribute: str):
        return getattr(importlib.import_module(self._name), attribute)


slicer_adapter = _LazyModule("LungFERegLib.slicer_adapter")

LIBRARY_NAME = "LungFERegLib"
#: Volume classes the CT selectors hide (and the default reference skips): label maps, and
#: tensor volumes with their vector subclass, whose arrays are not one CT value per voxel.
HIDDEN_VOLUME_TYPES = ("vtkMRMLLabelMapVolumeNode", "vtkMRMLTensorVolumeNode")
#: What LungFERegTest accepts from the graded mesher when gmsh is not usable: not installed
#: (the message says how to pip_install it) or installed with a library that does not load.
GMSH_UNAVAILABLE_PATTERN = r"gmsh.*(pip_install|does not load)"
BINARY_LABELMAP = "Binary labelmap"
DIVERGING_COLOR_NODE_ID = "vtkMRMLColorTableNodeFileDivergingBlueRed.txt"
SEQUENTIAL_COLOR_NODE_ID = "vtkMRMLColorTableNodeFileViridis.txt"


#
# LungFEReg
#

class LungFEReg(ScriptedLoadableModule):
    """Module description shown in Slicer's module panel."""

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = _("Lung FE Registration")
        self.parent.categories = [translate("qSlicerAbstractCoreModule", "Registration")]
        self.parent.dependencies = ["Segmentations", "SampleData", "Sequences"]
        self.parent.contributors = ["LungFEReg developers"]
        self.parent.helpText = _("""
Estimates how the lung deforms between an end-expiration (EE) and an end-inspiration (EI) CT:
the EE lung segment is meshed with tetrahedra, loaded like breathing does (pleural pressure,
diaphragm) and the loads are fitted until the deformed EE lung matches the EI lung segment.
Outputs: strain volumes on the reference CT grid (components in RAS axes, J, principal strains),
the EE mesh coloured by strain, the predicted EI surface coloured by surface error, an EE-to-EI
grid transform (put the EI CT under it to warp it into EE space) and summary tables.
Optional matched landmarks (two point lists, EE and EI, same order) pull the fit toward each pair;
their predicted EI positions are a new point list. Optional frames show the model at lung volumes
between EE and EI as sequences (transform, strain, J, mesh and the EE CT moved with them): play
the sequence browser to watch the lung breathe.
Optionally compares the strain with a registration transform or displacement field file.
""")
        self.parent.acknowledgementText = _("""
Method after Neelakantan, Mukherjee, Myers, Rizi and Avazmohammadi, "Physics-informed motion
registration of lung parenchyma across static CT images". Built on scikit-fem, pyamg, VTK and
SimpleITK.
""")
        slicer.app.connect("startupCompleted()", registerSampleData)


#
# Sample data: the synthetic phantom, generated locally (no download)
#

def registerSampleData() -> None:
    """Add the synthetic phantom to the Sample Data module (generated on click, no network).

    SampleDataSource needs one uri and file name per node even with a custom downloader (it takes
    their lengths); the phantom has no file, so both are placeholders that name that (``.invalid``
    never resolves). The Sample Data button calls ``customDownloader``; from Python use
    ``LungFERegLogic().loadPhantom()``, not ``SampleData.downloadSample`` (which downloads the uri).
    """
    import SampleData

    iconsPath = os.path.join(os.path.dirname(__file__), "Resources", "Icons")
    if hasattr(SampleData.SampleDataLogic, "registerCustomSampleDataCategory"):  # Slicer 5.12+
        SampleData.SampleDataLogic.registerCustomSampleDataCategory("LungFEReg", title=_("Lung FE Registration"))
    SampleData.SampleDataLogic.registerCustomSampleDataSource(
        category="LungFEReg",
        sampleName="LungFERegPhantom",
        thumbnailFileName=os.path.join(iconsPath, "LungFEReg.png"),
        uris="https://lungfereg.invalid/phantom-is-generated-locally",
        fileNames="LungFERegPhantom.generated-locally",
        nodeNames="LungFERegPhantom",
        customDownloader=_loadPhantomSample,
    )


def _loadPhantomSample(source=None):
    """SampleData custom downloader: build the phantom locally and add its nodes to the scene."""
    return LungFERegLogic().loadPhantom()


#
# LungFERegParameterNode
#

class FineMethod(enum.Enum):
    """Fine step after the coarse load fit (values are LungFERegLib.pipeline.FINE_METHODS)."""

    AUTO = "auto"
    PRESSURE_FIELD = "pressure-field"
    IMAGE = "image"
    DISTANCE = "distance"
    DISTANCE_HYPERELASTIC = "distance-hyperelastic"
    SPRINGS = "springs"
    HYPERELASTIC = "hyperelastic"
    DISPLACEMENT = "displacement"
    NONE = "none"

    def label(self) -> str:
        return self.value


class Material(enum.Enum):
    """Material of the interior and of the stress reported (LungFERegLib.pipeline.MATERIALS)."""

    LINEAR = "linear"
    NEO_HOOKEAN = "neo-hookean"

    def label(self) -> str:
        return self.value


class Mesher(enum.Enum):
    """Tet mesher (LungFERegLib.meshing.MESHERS): uniform isosurface stuffing, or graded with the
    optional gmsh package."""

    STUFFING = "stuffing"
    GMSH = "gmsh"

    def label(self) -> str:
        return self.value


class Hilum(enum.Enum):
    """What the fixed airway/hilum region may do (LungFERegLib.pipeline.HILUM_MODES): stay put,
    shift with its lung, or also deform (with the surface in the hyperelastic step, with the CTs
    in the image step); auto: deform with the image step (both CTs) and with
    distance-hyperelastic, else stay put."""

    AUTO = "auto"
    FIXED = "fixed"
    TRANSLATE = "translate"
    DEFORM = "deform"

    def label(self) -> str:
        return self.value


class Solver(enum.Enum):
    """Linear solver choice passed to the library."""

    AUTO = "auto"
    DIRECT = "direct"
    AMG = "amg"

    def label(self) -> str:
        return self.value


@parameterNodeWrapper
class LungFERegParameterNode:
    """Everything the user chooses. Segment IDs are plain strings (no GUI connector exists for
    segment selectors; the widget syncs them)."""

    eeSegmentation: vtkMRMLSegmentationNode
    eeSegmentId: str = ""
    eiSegmentation: vtkMRMLSegmentationNode
    eiSegmentId: str = ""
    referenceVolume: vtkMRMLScalarVolumeNode
    eiVolume: vtkMRMLScalarVolumeNode
    fixedSegmentation: vtkMRMLSegmentationNode
    fixedSegmentId: str = ""
    fixedMarkups: vtkMRMLMarkupsFiducialNode
    fixedRadiusMm: Annotated[float, WithinRange(0.5, 50.0)] = 5.0
    eeLandmarks: vtkMRMLMarkupsFiducialNode
    eiLandmarks: vtkMRMLMarkupsFiducialNode
    diaphragmSegmentation: vtkMRMLSegmentationNode
    diaphragmSegmentId: str = ""
    youngsModulusKPa: Annotated[float, WithinRange(0.01, 1.0e6)] = 1.0
    poissonRatio: Annotated[float, WithinRange(0.0, 0.499)] = 0.3
    meshSizeMm: Annotated[float, WithinRange(0.0, 50.0)] = 0.0
    mesher: Mesher = Mesher.STUFFING
    surfaceMeshSizeMm: Annotated[float, WithinRange(0.0, 50.0)] = 0.0
    fineMethod: FineMethod = FineMethod.AUTO
    material: Material = Material.LINEAR
    fieldSpacingMm: Annotated[float, WithinRange(0.0, 500.0)] = 0.0
    hyperelasticIterations: Annotated[int, WithinRange(0, 100)] = 0
    hyperelasticFarPower: Annotated[float, WithinRange(0.0, 8.0)] = 4.0
    stiffnessMap: vtkMRMLLabelMapVolumeNode
    regionalModuli: str = ""
    solver: Solver = Solver.AUTO
    greenLagrange: bool = True
    hilum: Hilum = Hilum.AUTO
    fitHuOffset: bool = True
    outputPrefix: str = "LungFEReg"
    createStrainVolumes: bool = True
    createModels: bool = True
    createTransform: bool = True
    frames: Annotated[int, WithinRange(0, 200)] = 0
    registrationTransform: vtkMRMLTransformNode
    registrationFile: pathlib.Path  # default Path() (".") means none
    registrationInverse: bool = False


#
# LungFERegWidget
#

class LungFERegWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    """GUI: maps widgets onto the parameter node and calls one logic method."""

    # segment selector widget name -> (node parameter, segment-id parameter)
    SEGMENT_SELECTORS = {
        "eeSegmentSelector": ("eeSegmentation", "eeSegmentId"),
        "eiSegmentSelector": ("eiSegmentation", "eiSegmentId"),
        "fixedSegmentSelector": ("fixedSegmentation", "fixedSegmentId"),
        "diaphragmSegmentSelector": ("diaphragmSegmentation", "diaphragmSegmentId"),
    }

    def __init__(self, parent=None) -> None:
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None
        self._updatingGui = False
        self._running = False
        self._cancelRequested = False

    def setup(self) -> None:
        ScriptedLoadableModuleWidget.setup(self)
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/LungFEReg.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)
        uiWidget.setMRMLScene(slicer.mrmlScene)
        self.logic = LungFERegLogic()

        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)

        self.ui.registrationFilePathLineEdit.filters = ctk.ctkPathLineEdit.Files
        self.ui.applyButton.connect("clicked(bool)", self.onApplyButton)
        self.ui.cancelButton.connect("clicked(bool)", self.onCancelButton)
        self.ui.loadPhantomButton.connect("clicked(bool)", self.onLoadPhantomButton)
        self.ui.progressBar.setRange(0, 100)
        self.ui.progressBar.value = 0

        self.initializeParameterNode()

    def _manualConnections(self) -> list:
        """(widget, signal, slot) of the widgets without a parameter-node connector (segment
        selectors, the registration file), connected with the parameter node and removed with it."""
        out = []
        for name in self.SEGMENT_SELECTORS:
            selector = getattr(self.ui, name)
            out.append((selector, "currentNodeChanged(vtkMRMLNode*)", self.updateParameterNodeFromSegmentSelectors))
            out.append((selector, "currentSegmentChanged(QString)", self.updateParameterNodeFromSegmentSelectors))
        out.append((self.ui.registrationFilePathLineEdit, "currentPathChanged(QString)", self.onRegistrationFileChanged))
        return out

    def cleanup(self) -> None:
        self.removeObservers()
        self.setParameterNode(None)

    def enter(self) -> None:
        self.initializeParameterNode()

    def exit(self) -> None:
        # no reaction to the parameter node or the hand-synced widgets while another module is shown
        self.setParameterNode(None)

    def onSceneStartClose(self, caller, event) -> None:
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event) -> None:
        if self.parent.isEntered:
            self.initializeParameterNode()

    def initializeParameterNode(self) -> None:
        self.setParameterNode(self.logic.getParameterNode())
        if not self._parameterNode.referenceVolume:
            volume = firstCtVolume()
            if volume is not None:
                self._parameterNode.referenceVolume = volume

    def setParameterNode(self, inputParameterNode: Optional[LungFERegParameterNode]) -> None:
        if self._parameterNode:
            if self._parameterNodeGuiTag is not None:
                self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
                self._parameterNodeGuiTag = None
            self.removeObserver(self._parameterNode.parameterNode, vtk.vtkCommand.ModifiedEvent, self.updateGuiFromParameterNode)
            for widget, signal, slot in self._manualConnections():
                widget.disconnect(signal, slot)
        self._parameterNode = inputParameterNode
        if self._parameterNode:
            # Widgets with a "SlicerParameterName" dynamic property in the .ui are connected here.
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)
            self.addObserver(self._parameterNode.parameterNode, vtk.vtkCommand.ModifiedEvent, self.updateGuiFromParameterNode)
            for widget, signal, slot in self._manualConnections():
                widget.connect(signal, slot)
            self.updateGuiFromParameterNode()

    def updateGuiFromParameterNode(self, caller=None, event=None) -> None:
        """Sync the widgets that have no parameter-node connector, and the buttons."""
        if self._parameterNode is None or self._updatingGui:
            return
        self._updatingGui = True
        try:
            for name, (nodeParam, idParam) in self.SEGMENT_SELECTORS.items():
                selector = getattr(self.ui, name)
                node = getattr(self._parameterNode, nodeParam)
                if selector.currentNode() != node:
                    selector.setCurrentNode(node)
                segmentId = getattr(self._parameterNode, idParam)
                if node is not None and segmentId and selector.currentSegmentID() != segmentId:
                    selector.setCurrentSegmentID(segmentId)
            path = slicer_adapter.optional_path(self._parameterNode.registrationFile) or ""
            if self.ui.registrationFilePathLineEdit.currentPath != path:
                self.ui.registrationFilePathLineEdit.currentPath = path
            self.updateButtons()
        finally:
            self._updatingGui = False
        # a selector that picked a segment by itself (its first one, for a new node) is what the
        # user sees: store it, so that the parameter node and Apply use the same segment
        self.updateParameterNodeFromSegmentSelectors()

    def updateParameterNodeFromSegmentSelectors(self, *args) -> None:
        if self._parameterNode is None or self._updatingGui:
            return
        p = self._parameterNode
        changed = {}
        for name, (nodeParam, idParam) in self.SEGMENT_SELECTORS.items():
            selector = getattr(self.ui, name)
            node, segmentId = selector.currentNode(), (selector.currentSegmentID() or "") if selector.currentNode() else ""
            if getattr(p, nodeParam) != node or getattr(p, idParam) != segmentId:
                changed[nodeParam], changed[idParam] = node, segmentId
        if changed:
            with slicer.util.NodeModify(p.parameterNode):
                for key, value in changed.items():
                    setattr(p, key, value)

    def onRegistrationFileChanged(self, path: str) -> None:
        if self._parameterNode is not None and not self._updatingGui:
            self._parameterNode.registrationFile = pathlib.Path(path) if path else pathlib.Path()

    def updateButtons(self) -> None:
        p = self._parameterNode
        ready = bool(p and p.eeSegmentation and p.eiSegmentation and p.referenceVolume)
        self.ui.applyButton.enabled = ready and not self._running
        self.ui.applyButton.toolTip = ("Fit the FE model and create the outputs." if ready
                                       else "Select the EE and EI lung segments and the reference CT.")
        self.ui.cancelButton.enabled = self._running
        self.ui.loadPhantomButton.enabled = not self._running

    def onProgress(self, fraction: float, message: str) -> None:
        """Progress callback handed to the logic: update the bar, keep the GUI alive, honour Cancel."""
        self.ui.progressBar.value = int(round(100.0 * min(max(fraction, 0.0), 1.0)))
        self.ui.statusLabel.text = message
        slicer.app.processEvents()
        if self._cancelRequested:
            from LungFERegLib import pipeline

            raise pipeline.Cancelled("cancelled by the user")

    def onCancelButton(self) -> None:
        self._cancelRequested = True
        self.ui.statusLabel.text = _("Cancelling...")

    def onLoadPhantomButton(self) -> None:
        with slicer.util.tryWithErrorDisplay(_("Failed to create the synthetic phantom."), waitCursor=True):
            nodes = self.logic.loadPhantom(progress=lambda f, m: self.onProgress(f, m))
            p = self._parameterNode
            with slicer.util.NodeModify(p.parameterNode):
                p.eeSegmentation, p.eeSegmentId = nodes["ee_segmentation"], nodes["ee_segment_id"]
                p.eiSegmentation, p.eiSegmentId = nodes["ei_segmentation"], nodes["ei_segment_id"]
                p.fixedSegmentation, p.fixedSegmentId = nodes["fixed_segmentation"], nodes["fixed_segment_id"]
                p.referenceVolume = nodes["ee_ct"]
                p.eiVolume = nodes["ei_ct"]
            self.ui.statusLabel.text = _("Phantom loaded.")

    def onApplyButton(self) -> None:
        if self._running:
            return
        self._running = True
        self._cancelRequested = False
        self.updateButtons()
        self.ui.progressBar.value = 0
        try:
            with slicer.util.tryWithErrorDisplay(_("LungFEReg failed."), waitCursor=True):
                self.logic.ensureDependencies(self.resourcePath("requirements.txt"))
                from LungFERegLib import pipeline

                self.updateParameterNodeFromSegmentSelectors()  # run on what the selectors show
                try:
                    nodes = self.logic.processParameterNode(self._parameterNode, progress=self.onProgress)
                except pipeline.Cancelled:
                    self.ui.statusLabel.text = _("Cancelled; no outputs were created.")
                    return
                except slicer_adapter.InputError as error:  # shown in the error dialog too
                    self.ui.statusLabel.text = _("Input error: {message}").format(message=error)
                    raise
                outputCount = sum(1 for key in nodes if key not in ("result", "comparison", "notes"))
                summary = nodes["result"].summary
                notes = [*slicer_adapter.run_notes(summary), *filter(None, [slicer_adapter.landmark_note(summary)]),
                         *nodes.get("notes", [])]
                done = _("Done: {count} output nodes created.").format(count=outputCount)
                self.ui.statusLabel.text = " ".join([done, *notes])
                self.ui.progressBar.value = 100
        finally:
            self._running = False
            self._cancelRequested = False
            self.updateButtons()

    def onReload(self) -> None:
        """Reload the library too: a plain reload re-runs only LungFEReg.py."""
        for name in [n for n in sys.modules if n == LIBRARY_NAME or n.startswith(LIBRARY_NAME + ".")]:
            del sys.modules[name]
        ScriptedLoadableModuleWidget.onReload(self)


#
# LungFERegLogic
#

class LungFERegLogic(ScriptedLoadableModuleLogic):
    """GUI-free: nodes -> library call -> new nodes. Usable from the Python console::

        logic = slicer.util.getModuleLogic("LungFEReg")  # or LungFERegLogic()
        nodes = logic.process(eeSeg, "lung", eiSeg, "lung", ctVolume)
    """

    def __init__(self) -> None:
        ScriptedLoadableModuleLogic.__init__(self)

    def getParameterNode(self):
        return LungFERegParameterNode(super().getParameterNode())

    # --- dependencies -----------------------------------------------------------------------

    @staticmethod
    def ensureDependencies(requirementsPath: str) -> None:
        """Install the missing packages of requirements.txt after asking the user. Slicer 5.12+:
        ``slicer.packaging.pip_ensure`` (asks, installs, offers a restart when an imported package
        was upgraded; skips under --testing). 5.10 (no slicer.packaging): the same steps with
        ``slicer.util``. Raises RuntimeError naming the packages when the user declines."""
        if importlib.util.find_spec("slicer.packaging") is not None:
            from slicer import packaging

            requirements = packaging.load_requirements(requirementsPath)
            missing = [str(r) for r in requirements if not packaging.pip_check(r)]
            try:
                packaging.pip_ensure(requirements, requester="LungFEReg")
            except RuntimeError as error:  # raised only when the user declines
                raise RuntimeError(f"LungFEReg cannot run without: {', '.join(missing)} ({error})") from None
            return
        with open(requirementsPath, encoding="utf-8") as f:
            missing = slicer_adapter.missing_distributions(slicer_adapter.parse_requirements(f.read()))
        if not missing:
            return
        if slicer.app.testingEnabled():  # as pip_ensure(skip_in_testing=True) does on 5.12
            logging.info("Testing mode is enabled: not installing %s", ", ".join(missing))
            return
        if not slicer.util.confirmOkCancelDisplay(
                _("LungFEReg needs these Python packages, which are not installed yet or are too old:")
                + "\n\n" + "\n".join(missing) + "\n\n" + _("Install or upgrade them now in Slicer's Python?"),
                _("LungFEReg - Install Python Packages")):
            raise RuntimeError("LungFEReg cannot run without: " + ", ".join(missing))
        before = slicer_adapter.installed_versions()
        slicer.util.pip_install(missing)
        # pyamg's wheels need a newer SciPy than 5.10 bundles: pip upgrades it, but the old SciPy
        # stays loaded in this process until Slicer restarts
        upgraded = slicer_adapter.upgraded_imported_distributions(before, slicer_adapter.installed_versions(),
                                                                  sys.modules)
        if upgraded:
            logging.warning("Upgraded packages that were already loaded (restart Slicer): %s", "; ".join(upgraded))
            if slicer.util.confirmYesNoDisplay(
                    _("These packages were upgraded while an older version was loaded; LungFEReg may fail "
                      "until Slicer is restarted:") + "\n\n" + "\n".join(upgraded) + "\n\n" + _("Restart now?"),
                    _("LungFEReg - Restart Recommended")):
                slicer.util.restart()
            raise RuntimeError("Restart Slicer to use the upgraded packages: " + "; ".join(upgraded))

    # --- inputs (MRML -> numpy) -------------------------------------------------------------

    @staticmethod
    def referenceGeometry(volume, what: str = "reference CT volume"):
        """LPS ImageGeometry of a volume node in world coordinates: its IJK-to-RAS matrix, composed
        with its parent transform when that is linear (Slicer resamples segments through
        transforms; volumes are read as arrays, so their placement must be applied here). A
        non-linear parent transform is refused: the grid would not be a grid in world space."""
        if volume is None or volume.GetImageData() is None:
            role = " (it defines the output grid)" if what == "reference CT volume" else ""
            raise slicer_adapter.InputError(f"select a {what} with image data{role}")
        matrix = vtk.vtkMatrix4x4()
        volume.GetIJKToRASMatrix(matrix)
        ijkToRas = slicer.util.arrayFromVTKMatrix(matrix)
        transformNode = volume.GetParentTransformNode()
        if transformNode is not None:
            if not transformNode.IsTransformToWorldLinear():
                raise slicer_adapter.InputError(
                    f"the {what} '{volume.GetName()}' is under the non-linear transform '{transformNode.GetName()}': "
                    "harden it first (Data module: right-click the volume, 'Harden transform') or remove the transform")
            toWorld = vtk.vtkMatrix4x4()
            transformNode.GetMatrixTransformToWorld(toWorld)
            ijkToRas = slicer.util.arrayFromVTKMatrix(toWorld) @ ijkToRas
        shape = tuple(reversed(volume.GetImageData().GetDimensions()))
        return slicer_adapter.geometry_from_ijk_to_ras(ijkToRas, shape)

    @staticmethod
    def segmentMask(segmentationNode, segmentIdOrName, referenceVolume, what: str) -> np.ndarray:
        """Boolean mask (k, j, i) of one segment on the reference volume's grid (a copy; Slicer
        resamples it through the parent transforms of both nodes). The input node is not changed:
        a segmentation without a binary labelmap (closed surfaces only) is converted on a copy."""
        if segmentationNode is None:
            raise slicer_adapter.InputError(f"select the {what} segmentation")
        segmentation = segmentationNode.GetSegmentation()
        ids = [segmentation.GetNthSegmentID(n) for n in range(segmentation.GetNumberOfSegments())]
        names = [segmentation.GetSegment(i).GetName() for i in ids]
        segmentId = slicer_adapter.resolve_segment_id(segmentIdOrName, ids, names, what)
        source = segmentationNode if segmentation.ContainsRepresentation(BINARY_LABELMAP) else None
        try:
            if source is None:
                source = _segmentCopy(segmentationNode, segmentId)
            mask = slicer.util.arrayFromSegmentBinaryLabelmap(source, segmentId, referenceVolume) != 0
        finally:
            if source is not None and source is not segmentationNode:
                slicer.mrmlScene.RemoveNode(source)
        if not mask.any():
            raise slicer_adapter.InputError(
                f"{what} segment '{segmentation.GetSegment(segmentId).GetName()}' is empty on the grid of "
                f"'{referenceVolume.GetName()}'; check that this volume covers it")
        return mask

    @staticmethod
    def eiMaskVolume(eiSegmentation, eiVolume, referenceVolume):
        """The volume whose grid the EI lung is read on: the EI CT if given, else the volume the EI
        segmentation was made on (its reference geometry node), else the EE reference (the EI lung
        usually reaches further down than the EE CT's field of view, so that is the last choice)."""
        if eiVolume is not None:
            return eiVolume
        if eiSegmentation is not None:
            own = eiSegmentation.GetNodeReference(slicer.vtkMRMLSegmentationNode.GetReferenceImageGeometryReferenceRole())
            if own is not None and own.IsA("vtkMRMLScalarVolumeNode") and own.GetImageData() is not None:
                return own
        return referenceVolume

    @staticmethod
    def landmarkPairs(eeLandmarks, eiLandmarks):
        """Matched landmarks (``LungFERegLib.landmarks.LandmarkPairs``, LPS mm) from the EE and EI
        point lists (world RAS, parent transforms applied), or None when neither is given.
        InputError when only one is given, or for lists the adapter refuses (different counts,
        unplaced or duplicate points)."""
        if eeLandmarks is None and eiLandmarks is None:
            return None
        if eeLandmarks is None or eiLandmarks is None:
            given, missing = ("EE", "EI") if eiLandmarks is None else ("EI", "EE")
            raise slicer_adapter.InputError(f"only {given} landmarks are selected: select the matching {missing} "
                                            "landmarks too, or clear both")
        lists = []
        for node in (eeLandmarks, eiLandmarks):
            count = node.GetNumberOfControlPoints()
            lists.append(slicer_adapter.landmarks_from_markups_ras(
                slicer.util.arrayFromMarkupsControlPoints(node, world=True),
                [node.GetNthControlPointLabel(n) for n in range(count)], node.GetName(),
                [node.GetNthControlPointPositionStatus(n) == slicer.vtkMRMLMarkupsNode.PositionDefined
                 for n in range(count)]))
        return slicer_adapter.landmark_pairs_from_markups(*lists)

    def registrationDisplacement(self, registrationTransform, registrationFile, registrationInverse, geometry,
                                 progress: Optional[Callable[[float, str], None]] = None):
        """Registration displacement u (k, j, i, 3) LPS mm on ``geometry`` from a transform node
        (its from-parent/resampling direction must map EE to EI) or a NiftyReg/ITK field file.
        A transform is sampled slab by slab (k), with ``progress(fraction, message)`` between."""
        if registrationTransform is not None:
            from vtk.util import numpy_support

            transform = registrationTransform.GetTransformFromParent()
            u = np.empty((*geometry.array_shape, 3), dtype=np.float32)
            slabs = slicer_adapter.k_slabs(geometry)
            for index, (k0, k1) in enumerate(slabs):
                if progress is not None:
                    progress(index / len(slabs), "Sampling the registration transform")
                centres = slicer_adapter.voxel_centres_ras(geometry, k0, k1)
                points, mapped = vtk.vtkPoints(), vtk.vtkPoints()
                points.SetData(numpy_support.numpy_to_vtk(centres, deep=True))
                transform.TransformPoints(points, mapped)
                u[k0:k1] = slicer_adapter.points_ras_to_lps(
                    numpy_support.vtk_to_numpy(mapped.GetData()) - centres).reshape(k1 - k0, *geometry.array_shape[1:], 3)
            return u
        from LungFERegLib import registration_fields

        u, fieldGeometry = registration_fields.read_displacement_field(
            registrationFile, inverse=registrationInverse, reference_geometry=geometry)
        if not fieldGeometry.same_grid(geometry):
            u = registration_fields.compose_fields([(u, fieldGeometry)], geometry)
        return u

    # --- the run ----------------------------------------------------------------------------

    def processParameterNode(self, parameterNode, progress: Optional[Callable[[float, str], None]] = None) -> dict:
        """Map a parameter node onto ``process``."""
        from LungFERegLib import pipeline

        p = parameterNode
        regionalModuli = slicer_adapter.regional_moduli_from_gui(p.stiffnessMap is not None, p.regionalModuli)
        options = pipeline.RegistrationOptions(
            mesh_size_mm=p.meshSizeMm if p.meshSizeMm > 0 else None,
            mesher=p.mesher.value,
            surface_mesh_size_mm=p.surfaceMeshSizeMm if p.surfaceMeshSizeMm > 0 else None,
            youngs_modulus_kpa=p.youngsModulusKPa,
            poisson_ratio=p.poissonRatio,
            fine=p.fineMethod.value,
            solver=p.solver.value,
            green_lagrange=p.greenLagrange,
            hilum=p.hilum.value,
            fit_hu_offset=p.fitHuOffset,
            material=p.material.value,
            field_spacing_mm=slicer_adapter.field_spacing_from_gui(p.fieldSpacingMm, p.fineMethod.value,
                                                                   p.eiVolume is not None),
            regional_moduli_kpa=regionalModuli,
            hyperelastic_iterations=slicer_adapter.hyperelastic_iterations_from_gui(
                p.hyperelasticIterations, p.fineMethod.value, p.eiVolume is not None),
            hyperelastic_far_power=slicer_adapter.far_power_from_gui(p.hyperelasticFarPower, p.fineMethod.value,
                                                                     p.eiVolume is not None),
            frames=p.frames,
        )
        return self.process(
            p.eeSegmentation, p.eeSegmentId, p.eiSegmentation, p.eiSegmentId, p.referenceVolume,
            fixedSegmentation=p.fixedSegmentation, fixedSegmentId=p.fixedSegmentId or None,
            fixedMarkups=p.fixedMarkups, fixedRadiusMm=p.fixedRadiusMm, options=options,
            registrationTransform=p.registrationTransform, progress=progress,
            registrationFile=slicer_adapter.optional_path(p.registrationFile),
            registrationInverse=p.registrationInverse,
            diaphragmSegmentation=p.diaphragmSegmentation, diaphragmSegmentId=p.diaphragmSegmentId or None,
            eiVolume=p.eiVolume, stiffnessMap=p.stiffnessMap, outputPrefix=p.outputPrefix,
            createStrainVolumes=p.createStrainVolumes, createModels=p.createModels,
            createTransform=p.createTransform, eeLandmarks=p.eeLandmarks, eiLandmarks=p.eiLandmarks)

    def process(self, eeSegmentation, eeSegmentId, eiSegmentation, eiSegmentId, referenceVolume,
                fixedSegmentation=None, fixedSegmentId=None, fixedMarkups=None, fixedRadiusMm=5.0,
                options=None, registrationTransform=None, progress=None, *,
                registrationFile=None, registrationInverse=False, diaphragmSegmentation=None,
                diaphragmSegmentId=None, eiVolume=None, stiffnessMap=None, outputPrefix="LungFEReg",
                createStrainVolumes=True, createModels=True, createTransform=True, eeLandmarks=None,
                eiLandmarks=None) -> dict:
        """Fit the FE model to an EE/EI segment pair and create output nodes (inputs are never
        modified).

        Segment IDs may also be segment names. The EE lung and the regions are read on
        ``referenceVolume``'s grid, which is also the output grid; the EI lung on a grid that
        contains it (``eiMaskVolume``). All positions are world RAS: volumes under a linear
        transform are placed by it, outputs are created in world coordinates (no parent).
        ``options``: ``LungFERegLib.pipeline.RegistrationOptions``.
        ``stiffnessMap``: a label map volume (any grid) whose labels ``options.regional_moduli_kpa``
        gives Young's moduli (regional stiffness, e.g. emphysema).
        ``eeLandmarks``, ``eiLandmarks``: matched point lists (vtkMRMLMarkupsFiducialNode, world RAS,
        the same count and order; both or neither): each EE point inside the EE lung pulls the fit
        toward its EI partner (``options.landmark_weight``, ``landmark_radius_mm``); output
        ``landmarks_predicted``, a point list of the predicted EI positions of the used ones.
        Frames: ``options.frames=N`` (or ``frame_volumes_ml``) adds sequences of the model at lung
        volumes between EE and EI, one per created output kind (transform EE -> frame, frame
        volumes ``slicer_adapter.FRAME_VOLUME_OUTPUTS``, mesh), the EE CT under the transform's
        proxy and one browser (``frames_browser``): play it to watch the lung breathe.
        ``progress(fraction, message)`` may raise ``pipeline.Cancelled`` to stop; nothing is
        created then (also when it is raised while the outputs are created). Returns {key: node}
        with keys from ``slicer_adapter.output_names`` plus ``result`` (the library's
        RegistrationResult, LPS), ``comparison`` (dict or None) and ``notes`` (warnings, str).
        """
        from LungFERegLib import pipeline

        def report(fraction, message):
            if progress is not None:
                progress(fraction, message)

        options = options or pipeline.RegistrationOptions()
        report(0.0, "Reading segments")
        geometry = self.referenceGeometry(referenceVolume)
        eeMask = self.segmentMask(eeSegmentation, eeSegmentId, referenceVolume, "EE lung")
        eiVolumeForMask = self.eiMaskVolume(eiSegmentation, eiVolume, referenceVolume)
        eiGeometry = self.referenceGeometry(eiVolumeForMask, "EI lung's volume")
        eiMask = self.segmentMask(eiSegmentation, eiSegmentId, eiVolumeForMask, "EI lung")
        fixedMask = None
        if fixedSegmentation is not None:
            fixedMask = self.segmentMask(fixedSegmentation, fixedSegmentId, referenceVolume, "fixed region")
        if fixedMarkups is not None:  # an empty markups node is an InputError, not silently ignored
            pointsRas = slicer.util.arrayFromMarkupsControlPoints(fixedMarkups, world=True)
            markupsMask = slicer_adapter.markups_ras_to_fixed_mask(pointsRas, fixedRadiusMm, geometry)
            fixedMask = markupsMask if fixedMask is None else (fixedMask | markupsMask)
        landmarks = self.landmarkPairs(eeLandmarks, eiLandmarks)
        diaphragmMask = None
        if diaphragmSegmentation is not None:
            diaphragmMask = self.segmentMask(diaphragmSegmentation, diaphragmSegmentId, referenceVolume, "diaphragm")
        notes = [note for note in (slicer_adapter.mask_border_note(eeMask, "EE lung"),
                                   slicer_adapter.mask_border_note(eiMask, "EI lung")) if note]
        for note in notes:
            logging.warning("LungFEReg: %s", note)
        images = {}
        if options.fine == "image" or (options.fine == "auto" and eiVolume is not None):
            if eiVolume is None:
                raise slicer_adapter.InputError(
                    "the image fine step needs the EI CT volume (and the reference volume as the EE CT)")
            images = {"ee_ct": slicer.util.arrayFromVolume(referenceVolume).astype(np.float32),
                      "ei_ct": slicer.util.arrayFromVolume(eiVolume).astype(np.float32),
                      "ei_ct_geometry": self.referenceGeometry(eiVolume, "EI CT volume")}
        if registrationTransform is not None and registrationFile:
            raise slicer_adapter.InputError("give either a registration transform node or a field file, not both")
        if stiffnessMap is not None:
            images["stiffness_labels"] = np.array(slicer.util.arrayFromVolume(stiffnessMap))
            images["stiffness_geometry"] = self.referenceGeometry(stiffnessMap, "stiffness map")

        result = pipeline.register(
            eeMask, geometry, eiMask, eiGeometry, options=options,
            fixed_mask=fixedMask, fixed_geometry=geometry, reference_geometry=geometry,
            diaphragm_mask=diaphragmMask, diaphragm_geometry=geometry, landmarks=landmarks,
            progress=lambda f, m: report(0.02 + 0.85 * f, m), **images)

        comparison = None
        if registrationTransform is not None or registrationFile:
            report(0.88, "Comparing with the registration field")
            from LungFERegLib import compare, registration_fields

            u = self.registrationDisplacement(registrationTransform, registrationFile, registrationInverse, geometry,
                                              progress=lambda f, m: report(0.88 + 0.03 * f, m))
            regStrain = registration_fields.field_strain(u, geometry, mask=result.grid_lung_mask)
            comparison = compare.compare_strain(result.grid_strain, regStrain, result.grid_lung_mask, geometry)

        names = slicer_adapter.output_names(outputPrefix, result.grid_strain.keys())
        created = self.createOutputs(result, comparison, names, createStrainVolumes, createModels, createTransform,
                                     progress=report, framesCt=referenceVolume)
        created["result"] = result
        created["comparison"] = comparison
        created["notes"] = notes
        return created

    # --- outputs (MRML) ---------------------------------------------------------------------

    def createOutputs(self, result, comparison, names, createStrainVolumes=True, createModels=True,
                      createTransform=True, progress: Optional[Callable[[float, str], None]] = None,
                      framesCt=None) -> dict:
        """Create the output nodes of one run, one at a time (float32 volumes, each converted
        just before it is added: a clinical grid's outputs never coexist as numpy copies), in a
        subject-hierarchy folder, with ``progress`` from 0.92 to 1.0 between them (and within the
        frames, frame by frame). If anything raises (also ``pipeline.Cancelled`` from ``progress``,
        up to its final 1.0 call), the nodes created so far are removed again, sequences and their
        proxies included. ``framesCt``: the volume shown moving under the frames' transform (the
        EE CT; its image data is shared, not copied)."""
        geometry = result.reference_geometry
        ijkToRas = slicer_adapter.ijk_to_ras_from_geometry(geometry)
        steps = []
        if createStrainVolumes:
            for name in result.grid_strain:
                steps.append((f"strain_{name}", lambda name=name: _addStrainVolume(
                    slicer_adapter.strain_component_ras(result.grid_strain, name), result.grid_lung_mask,
                    ijkToRas, names[f"strain_{name}"], name)))
        if createModels:
            steps.append(("models", lambda: _addMeshModels(result, names)))
        if createTransform:
            steps.append(("transform", lambda: _addGridTransform(
                slicer_adapter.grid_transform_ras(result.grid_displacement, geometry, dtype=np.float32),
                names["transform"])))
        if result.landmarks is not None and result.landmarks.used.any():
            steps.append(("landmarks_predicted", lambda: _addPredictedLandmarks(result, names["landmarks_predicted"])))
        if result.frames and (createStrainVolumes or createModels or createTransform):
            at = len(steps)  # the frames' share of the progress: their step's interval, frame by frame
            steps.append(("frames", lambda: _addFrameSequences(
                result, names, slicer_adapter.FRAME_VOLUME_OUTPUTS if createStrainVolumes else (), meshes=createModels,
                transforms=createTransform, ct=framesCt, progress=None if progress is None else
                lambda f, m: progress(0.92 + 0.08 * (at + f) / len(steps), m))))
        steps.append(("summary_table", lambda: _addStringTable(result.summary, names["summary_table"])))
        if comparison is not None:
            steps.append(("comparison_table", lambda: _addStringTable(comparison, names["comparison_table"])))
        with _removedOnError({}) as created:
            for index, (key, make) in enumerate(steps):
                if progress is not None:
                    progress(0.92 + 0.08 * index / len(steps), f"Creating output {key}")
                node = make()
                created.update(node if isinstance(node, dict) else {key: node})
            _putInFolder(list(created.values()), names["folder"])
            if progress is not None:
                progress(1.0, "Done")
        return created

    # --- sample data ------------------------------------------------------------------------

    def loadPhantom(self, seed: int = 0, progress=None) -> dict:
        """Build the synthetic phantom (LungFERegLib.phantom, no download) and add its CTs and
        EE/EI/fixed segmentations to the scene. Returns {"ee_ct", "ei_ct", "ee_segmentation",
        "ee_segment_id", "ei_segmentation", "ei_segment_id", "fixed_segmentation",
        "fixed_segment_id", "phantom"}."""
        from LungFERegLib import phantom as phantomModule

        phantom = phantomModule.make_phantom(seed=seed, progress=progress)
        ijkToRas = slicer_adapter.ijk_to_ras_from_geometry(phantom.geometry)
        out = {"phantom": phantom}
        out["ee_ct"] = slicer.util.addVolumeFromArray(phantom.ee_ct.astype(np.float32), ijkToRas, "LungFERegPhantom_EE_CT")
        out["ei_ct"] = slicer.util.addVolumeFromArray(phantom.ei_ct.astype(np.float32), ijkToRas, "LungFERegPhantom_EI_CT")
        for key, mask, name in (("ee", phantom.ee_mask, "EE"), ("ei", phantom.ei_mask, "EI"),
                                ("fixed", phantom.fixed_mask, "fixed")):
            reference = out["ei_ct"] if key == "ei" else out["ee_ct"]
            node, segmentId = segmentationFromMask(mask, ijkToRas, f"LungFERegPhantom_{name}_segmentation",
                                                   "lung" if key != "fixed" else "hilum", reference)
            out[f"{key}_segmentation"], out[f"{key}_segment_id"] = node, segmentId
        return out


#
# Small MRML helpers (all numerics live in LungFERegLib)
#

def firstCtVolume():
    """The first volume a CT selector lists (scalar volumes except HIDDEN_VOLUME_TYPES), or None:
    the default reference, chosen by the same rule as the selectors' hideChildNodeTypes."""
    for volume in slicer.util.getNodesByClass("vtkMRMLScalarVolumeNode"):  # subclasses included
        if not any(volume.IsA(hidden) for hidden in HIDDEN_VOLUME_TYPES):
            return volume
    return None


def _segmentCopy(segmentationNode, segmentId):
    """A temporary segmentation node holding a copy of one segment (same source representation,
    conversion parameters and parent transform), so that exporting it to a labelmap converts the
    copy and leaves the user's node as it was. The caller removes it."""
    copy = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSegmentationNode", "__LungFEReg_segment_copy__")
    copy.SetAndObserveTransformNodeID(segmentationNode.GetTransformNodeID())
    source, target = segmentationNode.GetSegmentation(), copy.GetSegmentation()
    target.SetSourceRepresentationName(source.GetSourceRepresentationName())
    target.CopyConversionParameters(source)
    if not target.CopySegmentFromSegmentation(source, segmentId, False):
        slicer.mrmlScene.RemoveNode(copy)
        raise RuntimeError(f"could not copy segment '{segmentId}' of '{segmentationNode.GetName()}'")
    return copy


def segmentationFromMask(mask, ijkToRas, nodeName, segmentName, referenceVolume=None):
    """New segmentation node with one segment from a boolean (k, j, i) mask on the grid of
    ``ijkToRas`` (imported through a temporary labelmap volume). Returns (node, segment ID)."""
    labelmap = slicer.util.addVolumeFromArray(np.asarray(mask, dtype=np.uint8), ijkToRas, nodeName + "_labelmap",
                                              "vtkMRMLLabelMapVolumeNode")
    try:
        segmentationNode = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSegmentationNode", nodeName)
        segmentationNode.CreateDefaultDisplayNodes()
        if referenceVolume is not None:
            segmentationNode.SetReferenceImageGeometryParameterFromVolumeNode(referenceVolume)
        if not slicer.modules.segmentations.logic().ImportLabelmapToSegmentationNode(labelmap, segmentationNode):
            slicer.mrmlScene.RemoveNode(segmentationNode)
            raise RuntimeError(f"could not import the {segmentName} mask into a segmentation")
    finally:
        slicer.mrmlScene.RemoveNode(labelmap)
    segmentation = segmentationNode.GetSegmentation()
    segmentId = segmentation.GetNthSegmentID(0)
    segmentation.GetSegment(segmentId).SetName(segmentName)
    return segmentationNode, segmentId


def _addStrainVolume(values, lungMask, ijkToRas, nodeName, strainName):
    """Scalar volume on the reference grid: a diverging colour map centred on the neutral value for
    signed outputs, a sequential one from 0 for the von Mises stress."""
    node = slicer.util.addVolumeFromArray(np.asarray(values, dtype=np.float32), ijkToRas, nodeName)
    _showStrainVolume(node, values, lungMask, strainName)
    return node


def _showStrainVolume(node, values, lungMask, strainName) -> None:
    """Colour map, window and level of a strain volume (an output, or a frames sequence's proxy)."""
    node.CreateDefaultDisplayNodes()
    diverging, window, level = slicer_adapter.volume_display(strainName, values, lungMask)
    display = node.GetDisplayNode()
    display.SetAndObserveColorNodeID(DIVERGING_COLOR_NODE_ID if diverging else SEQUENTIAL_COLOR_NODE_ID)
    display.AutoWindowLevelOff()
    display.SetWindowLevel(window, level)
    node.SetAttribute("LungFEReg.Quantity", strainName)
    node.SetAttribute("LungFEReg.Frame", "RAS axes (xz, yz sign-flipped from the library's LPS)")


def _addModel(mesh, nodeName, scalarName, location, colorNodeId, scalarRange):
    node = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLModelNode", nodeName)
    node.SetAndObserveMesh(mesh)
    return _showModelScalars(node, scalarName, location, colorNodeId, scalarRange)


def _showModelScalars(node, scalarName, location, colorNodeId, scalarRange):
    """Colour a model (an output, or a frames sequence's proxy) by one of its arrays."""
    node.CreateDefaultDisplayNodes()
    display = node.GetDisplayNode()
    display.SetActiveScalar(scalarName, location)
    display.SetAndObserveColorNodeID(colorNodeId)
    display.SetScalarRangeFlag(slicer.vtkMRMLDisplayNode.UseManualScalarRange)
    display.SetScalarRange(*scalarRange)
    display.SetScalarVisibility(True)
    return node


def _addMeshModels(result, names) -> dict:
    """EE mesh coloured by eps_zz, predicted EI surface coloured by surface error, true EI surface."""
    pointsRas = slicer_adapter.points_lps_to_ras(result.ee_mesh.points)
    displacementRas = slicer_adapter.points_lps_to_ras(result.displacement)
    cellData = {slicer_adapter.strain_array_name(k): v for k, v in slicer_adapter.strain_to_ras(result.element_strain).items()}
    eeMesh = slicer_adapter.tet_mesh_to_vtk(pointsRas, result.ee_mesh.tets, {"displacement_mm": displacementRas}, cellData)
    zz = cellData["eps_zz"]
    half = max(float(np.percentile(np.abs(zz), 99)), 1e-3)
    models = {"ee_mesh": _addModel(eeMesh, names["ee_mesh"], "eps_zz", vtk.vtkAssignAttribute.CELL_DATA,
                                   DIVERGING_COLOR_NODE_ID, (-half, half))}

    predictedLps = result.ee_mesh.points + result.displacement
    surfacePoints, triangles, error = slicer_adapter.boundary_surface_arrays(
        predictedLps, result.facets, result.surface_distance_mm, result.boundary_nodes)
    surface = slicer_adapter.triangles_to_vtk(slicer_adapter.points_lps_to_ras(surfacePoints), triangles,
                                              {"surface_error_mm": error})
    finite = error[np.isfinite(error)]
    top = max(float(np.percentile(finite, 99)), 1e-3) if finite.size else 1.0
    models["ei_mesh"] = _addModel(surface, names["ei_mesh"], "surface_error_mm", vtk.vtkAssignAttribute.POINT_DATA,
                                  SEQUENTIAL_COLOR_NODE_ID, (0.0, top))

    eiSurface = slicer_adapter.triangles_to_vtk(slicer_adapter.points_lps_to_ras(result.ei_surface_points),
                                                result.ei_surface_triangles)
    trueNode = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLModelNode", names["ei_surface"])
    trueNode.SetAndObserveMesh(eiSurface)
    trueNode.CreateDefaultDisplayNodes()
    trueNode.GetDisplayNode().SetOpacity(0.3)
    models["ei_surface"] = trueNode
    return models


def _addGridTransform(grid, nodeName):
    """Grid transform whose from-parent (resampling) direction maps EE points X to X + u(X)."""
    node = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLGridTransformNode", nodeName)
    node.SetAndObserveTransformFromParent(_orientedGridTransform(grid))
    node.SetAttribute("LungFEReg.Direction", "from parent (resampling): EE point X -> EI point X + u(X)")
    return node


def _orientedGridTransform(grid):
    """slicer.vtkOrientedGridTransform of ``slicer_adapter.GridTransformArrays`` (RAS), linear
    interpolation: TransformPoint(X) = X + u(X)."""
    transform = slicer.vtkOrientedGridTransform()
    transform.SetGridDirectionMatrix(slicer.util.vtkMatrixFromArray(grid.direction_matrix4()))
    transform.SetDisplacementGridData(slicer_adapter.displacement_grid_image(grid))  # vectors filled, tested
    transform.SetInterpolationModeToLinear()
    return transform


def _addPredictedLandmarks(result, nodeName):
    """Point list of the predicted EI positions (world RAS) of the landmarks the fit used, labelled
    as the EE list; the residuals are in the summary table."""
    points, labels = slicer_adapter.predicted_landmarks_ras(result.landmarks, result.landmark_residuals)
    node = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", nodeName)
    for (x, y, z), label in zip(points, labels):
        node.AddControlPoint(float(x), float(y), float(z), label)
    node.SetLocked(True)
    node.SetAttribute("LungFEReg.Frame", "world RAS: EE landmark X + u(X) of the fitted model")
    return node


@contextlib.contextmanager
def _removedOnError(created: dict):
    """Yield ``created`` ({key: node}); if the block raises (also ``pipeline.Cancelled``), remove
    those nodes from the scene and re-raise."""
    try:
        yield created
    except BaseException:
        for node in created.values():
            slicer.mrmlScene.RemoveNode(node)
        raise


def _addSequence(nodeName, created: dict, key: str):
    """An empty sequence node indexed by frame number (0 = EE), kept in ``created[key]``."""
    sequence = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSequenceNode", nodeName)
    sequence.SetIndexName("frame")
    sequence.SetIndexUnit("")
    created[key] = sequence
    return sequence


def _addFrameSequences(result, names, fields, meshes: bool, transforms: bool, ct=None, progress=None) -> dict:
    """The frames of ``result`` as sequences, frame 0 the EE state: one volume sequence per field of
    ``fields`` (float32, RAS axes), the mesh at each frame (``meshes``), the grid transform whose
    to-parent maps EE points X to the frame's X + u(X) (``transforms``), synchronised by one browser,
    plus ``ct`` shown through the transform's proxy (a node sharing the CT's image data, so that it
    moves with the mesh). Each frame is put on the grid, copied into its sequences (which deep-copy)
    and dropped before the next. Returns {key: node}, proxies included; on any error (also
    ``pipeline.Cancelled`` from ``progress``) the nodes made so far are removed."""
    geometry = result.reference_geometry
    ijkToRas = slicer.util.vtkMatrixFromArray(slicer_adapter.ijk_to_ras_from_geometry(geometry))
    with _removedOnError({}) as created:
        sequences = {f"frames_{name}": _addSequence(names[f"frames_{name}"], created, f"frames_{name}")
                     for name in fields}
        if meshes:
            sequences["frames_mesh"] = _addSequence(names["frames_mesh"], created, "frames_mesh")
        if transforms:
            sequences["frames_transform"] = _addSequence(names["frames_transform"], created, "frames_transform")
        count = len(result.frames) + 1
        last = {}
        for n, (frame, u, cells) in enumerate(slicer_adapter.frame_grids(result, fields)):
            if progress is not None:
                progress(n / count, f"Creating frame {frame.index} of {count - 1}")
            value = slicer_adapter.frame_index_value(frame)
            for name in fields:
                volume = slicer.vtkMRMLScalarVolumeNode()
                volume.SetIJKToRASMatrix(ijkToRas)
                slicer.util.updateVolumeFromArray(volume, cells[name])
                sequences[f"frames_{name}"].SetDataNodeAtValue(volume, value)
                if n == count - 1:
                    last[name] = cells[name]
            if meshes:
                model = slicer.vtkMRMLModelNode()
                model.SetAndObserveMesh(slicer_adapter.tet_mesh_to_vtk(
                    slicer_adapter.points_lps_to_ras(result.ee_mesh.points + frame.displacement), result.ee_mesh.tets,
                    {"displacement_mm": slicer_adapter.points_lps_to_ras(frame.displacement)},
                    {"J": frame.element_strain["J"]}))
                sequences["frames_mesh"].SetDataNodeAtValue(model, value)
            if transforms:
                transform = slicer.vtkMRMLGridTransformNode()
                transform.SetAndObserveTransformToParent(_orientedGridTransform(
                    slicer_adapter.grid_transform_ras(u, geometry, dtype=np.float32)))
                sequences["frames_transform"].SetDataNodeAtValue(transform, value)
        browser = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSequenceBrowserNode", names["frames_browser"])
        created["frames_browser"] = browser
        first, *others = sequences.values()
        # 5.10 and 5.12 name it "Master" (vtkMRMLSequenceBrowserNode.h); later releases "Primary"
        setPrimary = getattr(browser, "SetAndObservePrimarySequenceNodeID", None) or browser.SetAndObserveMasterSequenceNodeID
        setPrimary(first.GetID())
        for sequence in others:
            browser.AddSynchronizedSequenceNodeID(sequence.GetID())
        browser.SetPlaybackLooped(True)
        browser.SetPlaybackRateFps(4.0)
        browser.SetSelectedItemNumber(0)
        slicer.modules.sequences.logic().UpdateProxyNodesFromSequences(browser)
        for key, sequence in sequences.items():
            created[key + "_proxy"] = browser.GetProxyNode(sequence)
        for name in fields:
            _showStrainVolume(created[f"frames_{name}_proxy"], last[name], result.grid_lung_mask, name)
        if meshes:
            top = max(float(np.percentile(np.abs(result.frames[-1].element_strain["J"] - 1), 99)), 1e-3)
            _showModelScalars(created["frames_mesh_proxy"], "J", vtk.vtkAssignAttribute.CELL_DATA,
                              DIVERGING_COLOR_NODE_ID, (1 - top, 1 + top))
        if transforms:
            created["frames_transform_proxy"].SetAttribute(
                "LungFEReg.Direction", "to parent: EE point X -> the frame's X + u(X); put EE data under it")
            if ct is not None:
                moving = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", names["frames_ct"])
                created["frames_ct"] = moving
                moving.SetIJKToRASMatrix(ijkToRas)
                moving.SetAndObserveImageData(ct.GetImageData())  # shared, no copy
                moving.CreateDefaultDisplayNodes()
                moving.SetAndObserveTransformNodeID(created["frames_transform_proxy"].GetID())
        if progress is not None:
            progress(1.0, "Frames created")
    return created


def _addStringTable(nested, nodeName):
    """Table node with Quantity / Value / Unit string columns from a nested dict."""
    columns, columnNames = slicer_adapter.summary_to_table_columns(nested)
    node = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLTableNode", nodeName)
    for values, columnName in zip(columns, columnNames):
        array = vtk.vtkStringArray()
        array.SetName(columnName)
        array.SetNumberOfValues(len(values))
        for row, value in enumerate(values):
            array.SetValue(row, str(value))
        node.AddColumn(array)
    return node


def _putInFolder(nodes, folderName):
    shNode = slicer.vtkMRMLSubjectHierarchyNode.GetSubjectHierarchyNode(slicer.mrmlScene)
    folder = shNode.CreateFolderItem(shNode.GetSceneItemID(), folderName)
    for node in nodes:
        shNode.SetItemParent(shNode.GetItemByDataNode(node), folder)


#
# LungFERegTest
#

class LungFERegTest(ScriptedLoadableModuleTest):
    """Headless end-to-end test on the synthetic phantom (no network):
    Slicer --no-main-window --testing ... (ctest py_LungFEReg)."""

    def setUp(self):
        slicer.mrmlScene.Clear()

    def runTest(self):
        self.setUp()
        self.test_LungFERegPhantomEndToEnd()
        self.setUp()
        self.test_LungFERegCancel()
        self.setUp()
        self.test_LungFERegParameterNodeStiffnessMaterial()
        self.setUp()
        self.test_LungFERegParameterNodeGradedMesher()
        self.setUp()
        self.test_LungFERegParameterNodeHyperelastic()
        self.setUp()
        self.test_LungFERegCancelWhileCreatingOutputs()
        self.setUp()
        self.test_LungFERegClosedSurfaceInputUnchanged()
        self.setUp()
        self.test_LungFERegFramesAndLandmarks()

    def _ensureDependencies(self):
        """Skip (not install) when requirements are missing: under --testing nothing is installed,
        as pip_ensure(skip_in_testing=True) does; install them once by hand (README)."""
        requirements = os.path.join(os.path.dirname(__file__), "Resources", "requirements.txt")
        LungFERegLogic.ensureDependencies(requirements)  # logs, installs nothing under --testing
        with open(requirements, encoding="utf-8") as f:
            missing = slicer_adapter.missing_distributions(slicer_adapter.parse_requirements(f.read()))
        if missing:
            self.skipTest("LungFEReg's Python packages are not installed: " + ", ".join(missing)
                          + " (install them in Slicer's Python console: slicer.util.pip_install(...), see README)")

    def _phantomParameterNode(self, logic):
        """Load the phantom and set it as the parameter node's inputs (EE, EI and fixed segments,
        the EE CT as reference); returns (parameter node, loadPhantom's nodes)."""
        inputs = logic.loadPhantom()
        p = logic.getParameterNode()
        p.eeSegmentation, p.eeSegmentId = inputs["ee_segmentation"], inputs["ee_segment_id"]
        p.eiSegmentation, p.eiSegmentId = inputs["ei_segmentation"], inputs["ei_segment_id"]
        p.referenceVolume = inputs["ee_ct"]
        p.fixedSegmentation, p.fixedSegmentId = inputs["fixed_segmentation"], inputs["fixed_segment_id"]
        return p, inputs

    def _coarseOptions(self):
        from LungFERegLib import pipeline

        return pipeline.RegistrationOptions(mesh_size_mm=3.0, fine="none", green_lagrange=False)

    def test_LungFERegPhantomEndToEnd(self):
        self.delayDisplay("Building the phantom")
        self._ensureDependencies()
        logic = LungFERegLogic()
        inputs = logic.loadPhantom()
        phantom = inputs["phantom"]
        ct = inputs["ee_ct"]
        volumesBefore = len(slicer.util.getNodesByClass("vtkMRMLScalarVolumeNode"))
        eeArrayBefore = slicer.util.arrayFromSegmentBinaryLabelmap(inputs["ee_segmentation"], inputs["ee_segment_id"], ct).copy()

        self.delayDisplay("Running the FE fit")
        fractions = []
        nodes = logic.process(inputs["ee_segmentation"], inputs["ee_segment_id"], inputs["ei_segmentation"], "lung",
                              ct, fixedSegmentation=inputs["fixed_segmentation"],
                              fixedSegmentId=inputs["fixed_segment_id"], options=self._coarseOptions(),
                              progress=lambda f, m: fractions.append(f))
        self.assertTrue(fractions and fractions[-1] == 1.0)

        # inputs untouched
        eeArrayAfter = slicer.util.arrayFromSegmentBinaryLabelmap(inputs["ee_segmentation"], inputs["ee_segment_id"], ct)
        self.assertTrue(np.array_equal(eeArrayBefore, eeArrayAfter))

        # strain volumes on the reference grid
        ctMatrix, outMatrix = vtk.vtkMatrix4x4(), vtk.vtkMatrix4x4()
        ct.GetIJKToRASMatrix(ctMatrix)
        for key in ("strain_xx", "strain_zz", "strain_xz", "strain_J", "strain_e1"):
            self.assertIn(key, nodes)
            nodes[key].GetIJKToRASMatrix(outMatrix)
            self.assertTrue(np.allclose(slicer.util.arrayFromVTKMatrix(outMatrix), slicer.util.arrayFromVTKMatrix(ctMatrix)))
            self.assertEqual(slicer.util.arrayFromVolume(nodes[key]).shape, slicer.util.arrayFromVolume(ct).shape)
        self.assertGreater(len(slicer.util.getNodesByClass("vtkMRMLScalarVolumeNode")), volumesBefore)
        lung = nodes["result"].grid_lung_mask
        jacobian = slicer.util.arrayFromVolume(nodes["strain_J"])
        self.assertGreater(float(jacobian[lung].mean()), 1.0)
        # eps_zz is frame invariant: compare with the analytic truth
        feZz = float(slicer.util.arrayFromVolume(nodes["strain_zz"])[lung].mean())
        truthZz = float(phantom.truth_strain["zz"][phantom.ee_mask].mean())
        self.assertLess(abs(feZz - truthZz), max(0.05, 0.5 * abs(truthZz)), f"eps_zz FE {feZz:.3f} vs truth {truthZz:.3f}")
        # xz is stored in RAS axes: sign-flipped from the library's LPS value
        xzLps = nodes["result"].grid_strain["xz"]
        self.assertTrue(np.allclose(slicer.util.arrayFromVolume(nodes["strain_xz"]), -xzLps.astype(np.float32), atol=1e-6))

        # transform: from-parent maps an EE point at the lung base downward (RAS z decreases)
        centresRas = slicer_adapter.voxel_centres_ras(phantom.geometry)
        eeVoxels = np.flatnonzero(lung.ravel())
        baseVoxel = eeVoxels[np.argmin(centresRas[eeVoxels, 2])]
        base = centresRas[baseVoxel]
        moved = np.array(nodes["transform"].GetTransformFromParent().TransformPoint(base.tolist()))
        self.assertLess(moved[2], base[2])
        uLps = slicer_adapter.points_ras_to_lps(moved - base)
        self.assertTrue(np.allclose(uLps, nodes["result"].grid_displacement.reshape(-1, 3)[baseVoxel], atol=1e-3))

        # models and surface error bound
        self.assertEqual(nodes["ee_mesh"].GetMesh().GetNumberOfCells(), nodes["result"].ee_mesh.n_tets)
        error = slicer.util.arrayFromModelPointData(nodes["ei_mesh"], "surface_error_mm")
        self.assertLess(float(np.percentile(error[np.isfinite(error)], 95)), 3.0)

        # summary table rows
        table = nodes["summary_table"]
        self.assertGreater(table.GetNumberOfRows(), 5)
        self.assertEqual(table.GetTable().GetColumnName(0), "Quantity")
        self.delayDisplay("End-to-end test passed")

    def test_LungFERegParameterNodeStiffnessMaterial(self):
        """The GUI path (parameter node -> processParameterNode): a label map volume makes the
        superior half 10x stiffer, with the neo-Hookean material; the stiff half expands less."""
        self.delayDisplay("Regional stiffness and neo-Hookean material from the parameter node")
        self._ensureDependencies()
        logic = LungFERegLogic()
        p, inputs = self._phantomParameterNode(logic)
        ct = inputs["ee_ct"]
        geometry = logic.referenceGeometry(ct)
        zRas = slicer_adapter.voxel_centres_ras(geometry)[:, 2].reshape(geometry.array_shape)
        eeMask = slicer.util.arrayFromSegmentBinaryLabelmap(inputs["ee_segmentation"], inputs["ee_segment_id"], ct) > 0
        zCut = float(np.median(zRas[eeMask]))
        labels = np.where(zRas > zCut, 2, 1).astype(np.int16)
        labelMap = slicer.util.addVolumeFromArray(labels, slicer_adapter.ijk_to_ras_from_geometry(geometry),
                                                  "stiffness labels", "vtkMRMLLabelMapVolumeNode")
        p.meshSizeMm, p.fineMethod, p.greenLagrange = 3.0, FineMethod.NONE, False
        p.material = Material.NEO_HOOKEAN
        p.stiffnessMap, p.regionalModuli = labelMap, "2=10"
        p.createModels = p.createTransform = False
        result = logic.processParameterNode(p)["result"]
        options = result.summary["options"]
        self.assertEqual(options["material"], "neo-hookean")
        self.assertEqual(options["regional_E_kPa"]["2"]["E_kPa"], 10.0)
        # superior in RAS is superior in LPS too (z is not flipped)
        upper = result.ee_mesh.points[result.ee_mesh.tets].mean(axis=1)[:, 2] > zCut
        J = result.element_strain["J"]
        self.assertLess(float(np.mean(J[upper] - 1)), float(np.mean(J[~upper] - 1)))
        p.regionalModuli = ""
        with self.assertRaises(slicer_adapter.InputError):  # a map without moduli is refused, naming both widgets
            logic.processParameterNode(p)
        self.delayDisplay("Parameter node test passed")

    def test_LungFERegParameterNodeGradedMesher(self):
        """The mesher widgets reach the library: with gmsh installed, a graded mesh whose boundary
        triangles are the surface mesh size; without it, an error that says how to install it."""
        self.delayDisplay("Graded mesher from the parameter node")
        self._ensureDependencies()
        logic = LungFERegLogic()
        p, _ = self._phantomParameterNode(logic)
        p.meshSizeMm, p.fineMethod, p.greenLagrange = 3.0, FineMethod.NONE, False
        p.mesher, p.surfaceMeshSizeMm = Mesher.GMSH, 1.5
        p.createModels = p.createTransform = False
        try:
            import gmsh  # noqa: F401
        except (ImportError, OSError):  # not installed, or installed with a library that does not load
            with self.assertRaisesRegex(slicer_adapter.InputError, GMSH_UNAVAILABLE_PATTERN):
                logic.processParameterNode(p)
            return
        result = logic.processParameterNode(p)["result"]
        options = result.summary["options"]
        self.assertEqual(options["mesher"], "gmsh")
        self.assertEqual(options["surface_mesh_size_mm"], 1.5)
        edges = result.ee_mesh.points[result.facets] - result.ee_mesh.points[np.roll(result.facets, 1, axis=1)]
        self.assertLess(float(np.median(np.linalg.norm(edges, axis=2))), 2.0)
        self.delayDisplay("Graded mesher test passed")

    def test_LungFERegParameterNodeHyperelastic(self):
        """The hyperelastic fine step from the parameter node, with the hilum free to deform and the
        far points weighted: it fits the surface closer than the coarse fit, inverts no element,
        reports the neo-Hookean stress and how far the released hilum moved."""
        self.delayDisplay("Hyperelastic fine step from the parameter node")
        self._ensureDependencies()
        logic = LungFERegLogic()
        p, _ = self._phantomParameterNode(logic)
        p.meshSizeMm, p.fineMethod, p.greenLagrange = 3.0, FineMethod.HYPERELASTIC, False
        p.hyperelasticIterations, p.hilum, p.hyperelasticFarPower = 6, Hilum.DEFORM, 4.0
        p.createModels = p.createTransform = False
        summary = logic.processParameterNode(p)["result"].summary
        self.assertEqual(len(summary["loads"]["fine_info"]["line_search_steps"]), 6)
        self.assertEqual(summary["options"]["hilum"], "deform")
        self.assertTrue(summary["loads"]["fine_info"]["hilum_released"])
        self.assertEqual(summary["loads"]["fine_info"]["far_power"], 4.0)
        self.assertGreater(summary["loads"]["fine_info"]["hilum_motion_mm"]["max"], 0.0)
        self.assertEqual(summary["options"]["fine"], "hyperelastic")
        self.assertEqual(summary["options"]["material"], "neo-hookean")
        self.assertEqual(summary["mesh"]["inverted_elements"], 0)
        self.assertLess(summary["loads"]["fine_rms_residual_mm"], 0.5 * summary["loads"]["coarse_rms_residual_mm"])
        self.delayDisplay("Hyperelastic test passed")

    def _assertCancelLeavesNoNodes(self, cancelNow) -> list:
        """Run the coarse phantom fit with a progress callback that raises Cancelled when
        ``cancelNow(fraction, calls so far)``; the scene must end as it began. Returns the calls."""
        self._ensureDependencies()
        from LungFERegLib import pipeline

        logic = LungFERegLogic()
        inputs = logic.loadPhantom()
        nodesBefore = slicer.mrmlScene.GetNumberOfNodes()
        calls = []

        def cancel(fraction, message):
            calls.append(fraction)
            if cancelNow(fraction, len(calls)):
                raise pipeline.Cancelled("test cancel")

        with self.assertRaises(pipeline.Cancelled):
            logic.process(inputs["ee_segmentation"], inputs["ee_segment_id"], inputs["ei_segmentation"],
                          inputs["ei_segment_id"], inputs["ee_ct"], options=self._coarseOptions(),
                          progress=cancel)
        self.assertEqual(slicer.mrmlScene.GetNumberOfNodes(), nodesBefore)
        return calls

    def test_LungFERegCancel(self):
        self.delayDisplay("Checking cancel")
        calls = self._assertCancelLeavesNoNodes(lambda fraction, count: count >= 3)
        self.assertEqual(len(calls), 3)
        self.delayDisplay("Cancel test passed")

    def test_LungFERegCancelWhileCreatingOutputs(self):
        """A Cancel processed by the last progress call (after every output exists) leaves none."""
        self.delayDisplay("Checking cancel while the outputs are created")
        calls = self._assertCancelLeavesNoNodes(lambda fraction, count: fraction >= 1.0)
        self.assertEqual(calls[-1], 1.0)
        self.delayDisplay("Cancel-at-the-end test passed")

    def test_LungFERegClosedSurfaceInputUnchanged(self):
        """An EI lung given as closed surfaces only is read without adding a labelmap to it."""
        self.delayDisplay("Closed-surface input stays as it was")
        logic = LungFERegLogic()
        inputs = logic.loadPhantom()
        labelmapNode = inputs["ei_segmentation"]
        labelmapNode.CreateClosedSurfaceRepresentation()
        surfaceNode = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLSegmentationNode", "EI surfaces")
        surfaceNode.GetSegmentation().SetSourceRepresentationName("Closed surface")
        surfaceNode.GetSegmentation().CopySegmentFromSegmentation(labelmapNode.GetSegmentation(), inputs["ei_segment_id"], False)
        surfaceNode.RemoveBinaryLabelmapRepresentation()
        self.assertFalse(surfaceNode.GetSegmentation().ContainsRepresentation(BINARY_LABELMAP))
        nodesBefore = slicer.mrmlScene.GetNumberOfNodes()
        mask = logic.segmentMask(surfaceNode, inputs["ei_segment_id"], inputs["ei_ct"], "EI lung")
        self.assertGreater(int(mask.sum()), 0.8 * int(inputs["phantom"].ei_mask.sum()))
        self.assertFalse(surfaceNode.GetSegmentation().ContainsRepresentation(BINARY_LABELMAP))
        self.assertEqual(slicer.mrmlScene.GetNumberOfNodes(), nodesBefore)
        self.delayDisplay("Closed-surface input test passed")

    def test_LungFERegFramesAndLandmarks(self):
        """The GUI path with two frames and matched landmarks (from the phantom's analytic map): the
        predicted landmarks are the used ones, nearer their EI partners than before; the frames are
        synchronised sequences whose last J volume is the main one; a short EI list is refused."""
        self.delayDisplay("Frames and landmarks from the parameter node")
        self._ensureDependencies()
        from LungFERegLib import phantom as phantomModule

        logic = LungFERegLogic()
        p, inputs = self._phantomParameterNode(logic)
        phantom = inputs["phantom"]
        geometry = phantom.geometry
        inner = np.argwhere(phantom.ee_mask)
        inner = inner[np.linspace(len(inner) // 4, 3 * len(inner) // 4, 6).astype(int)]
        eePoints = geometry.index_to_lps(inner[:, ::-1].astype(float))
        eiPoints = eePoints + phantomModule.truth_displacement_at(eePoints, phantom.parameters)
        lists = []
        for name, points in (("EE landmarks", eePoints), ("EI landmarks", eiPoints)):
            node = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", name)
            for n, (x, y, z) in enumerate(slicer_adapter.points_lps_to_ras(points)):
                node.AddControlPoint(float(x), float(y), float(z), f"L{n + 1}")
            lists.append(node)
        p.eeLandmarks, p.eiLandmarks = lists
        p.meshSizeMm, p.fineMethod, p.greenLagrange, p.frames = 3.0, FineMethod.NONE, False, 2
        nodes = logic.processParameterNode(p)
        result = nodes["result"]
        record = result.summary["landmarks"]
        self.assertEqual(record["count"], 6)
        self.assertLess(record["residual_after_mm"]["mean"], record["residual_before_mm"]["mean"])
        predicted = nodes["landmarks_predicted"]
        self.assertEqual(predicted.GetNumberOfControlPoints(), record["used"])
        browser = nodes["frames_browser"]
        self.assertEqual(browser.GetNumberOfSynchronizedSequenceNodes(True),
                         len(slicer_adapter.FRAME_VOLUME_OUTPUTS) + 2)
        self.assertEqual(nodes["frames_J"].GetNumberOfDataNodes(), 3)
        lastJ = slicer.util.arrayFromVolume(nodes["frames_J"].GetDataNodeAtValue("2"))
        self.assertTrue(np.allclose(lastJ, result.grid_strain["J"], atol=1e-5))
        self.assertIsNotNone(browser.GetProxyNode(nodes["frames_transform"]))
        self.assertEqual(nodes["frames_ct"].GetParentTransformNode().GetID(), nodes["frames_transform_proxy"].GetID())
        lists[1].RemoveNthControlPoint(0)
        with self.assertRaisesRegex(slicer_adapter.InputError, "has 6 points and the EI"):
            logic.processParameterNode(p)
        self.delayDisplay("Frames and landmarks test passed")
