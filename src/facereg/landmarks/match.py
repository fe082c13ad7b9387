"""Structural landmark matching (paper Sec. III-A, eqs. 1-4): one landmarked model -> an input scan.

Every model landmark v_m is assigned an input point v_i minimising

    E(v_m, v_i) = lam d_A + (1 - lam) d_S [+ prior_weight |v_i - P0_m| / prior_mm]  (eq. 1)
    d_A = lam_a d_UV + (1 - lam_a) d_HK,  d_UV = |mu_UV(m) - mu_UV(i)| / C_UV,
                                          d_HK = |mu_HK(m) - mu_HK(i)| / C_HK     (eq. 2)
    d_S = mean over the edges (m, j) of G_m of c_vec(P0_j - P0_m, Pd_j - x_i)     (eq. 3)
    c_vec(v1, v2) = lam_s |cos(theta) - 1| / 2 + (1 - lam_s) ||v1| - |v2|| / C_S  (eq. 4)

with P0 the model landmarks after the pre-alignment (the model graph G_m in the input frame) and
Pd the deformation graph G_d. All weights are keyword arguments; lam = lam_a = lam_s = 0.5 (the
paper's values). The bracketed prior is our addition (see "Choices" below).

Pipeline
--------
1. Similarity pre-alignment (:func:`facereg.landmarks.align.align_hypotheses`): starts from
   the input's nose-tip candidates whatever its pose and framing (:mod:`facereg.landmarks.init`),
   trimmed point-to-plane ICP of the model's face onto the input. Each run is checked
   (:mod:`facereg.landmarks.plausibility`); an implausible one moves to the next distinct start
   (5 at most), and the result says whether any was plausible (the CLI exits 3 when none is). A
   model that did not see some landmarks whose mirror partners it saw first gets its far side
   filled in by its mirror image (see "Unseen model landmarks" below). A
   start whose fit leaves the model's nose in the air or most of its face off the scan stops
   before the deformation, one whose deformed brows, nose and eyes are out of shape right
   after it (:func:`_match_once`'s ``give_up_shape_distance``): a refused scan costs about one
   full run plus a deformation per further start, not five runs.
2. Non-rigid pre-alignment (:func:`facereg.landmarks.align.deform_model`, ``deform=True``): a
   smooth embedded-deformation field (~270 nodes 10 mm apart, ~1000 samples each way,
   point-to-plane, bending stiffness relaxed 30 -> 0.1 over 6 stages of 2 iterations, sparse
   solves, ~0.35 s) fits the model's face to the input; the model landmarks carried by the field,
   put on the input surface, are P0 = G_m. This is the paper's deformation-graph idea made
   dense: the graph's edges are then compared against a model already bent onto this face
   (expression and identity), not against a rigid copy. Model landmarks farther than 2 mm from
   the model surface (e.g. points its scanner did not see) keep their own position, are carried
   by the field too, and are matched by structure alone (lam = 0 for them). The field is cut
   along the lip seam and starts from the best jaw opening, so a closed model mouth follows an
   opened one (see :mod:`facereg.landmarks.align`).
3. Attributes: mu_UV = vertex colour (:func:`facereg.attributes.vertex_colors`, blurred ~1.5 mm),
   z-scored per channel over each face (``color_normalize``); none when either mesh lacks real
   colour (e.g. the menpo3d template's false colours), then d_A = d_HK. d_UV compares either
   the texture around the two points (``appearance="patch"``, default: normalised
   cross-correlation of a 10 mm square of the deformed model's texture with the input's, in one
   frontal view, :mod:`facereg.landmarks.patches`) or the colour at them (``"point"``, the
   paper's mu_UV). mu_HK =
   :func:`facereg.attributes.hk_attribute` (soft Table I classes) from quadric-fit curvatures over
   a ball of `curvature_radius_mm`, computed only at the model landmarks and within gate + refine
   radius of P0 on the input (``vertex_mask``).
4. Candidates (the input graph G_i): :func:`facereg.landmarks.candidates.detect_candidates` on a
   sub-mesh within the gate of P0 (Shi-Tomasi corners on the texture + curvature extrema + a
   fallback grid, 3 mm apart).
5. Greedy assignment: G_d starts as G_m (pinned landmarks at their pinned positions). Each step
   evaluates E for every unassigned landmark against the candidates within `gate_radius_mm` of
   its current G_d position, assigns the globally cheapest pair, and updates G_d. A candidate
   serves one landmark (the paper's isomorphism).
6. Refinement (``refine_radius_mm``, 5 mm): each landmark moves to the input vertex within that
   radius minimising the same E with its neighbours at their final positions (two sweeps); on a
   pair with colour on both sides its own deformed-model point P0 competes too
   (``keep_prior_point``, see "Refinement: the deformed model's own point").
7. Mouth corners (``lip_corners``, inputs with real colour): moved outward to the ends of the
   input's lip colour (:mod:`facereg.landmarks.mouth`; see "Mouth corners from the lip colour").

Measurements (bench/landmarks.py; tuned on a synthetic database of seed 1, 4-6 subjects, final
figures on seed 0 in bench/results/landmarks.json)
---------------------------------------------------------------------------------------------
Protocols II + III, 4 subjects of seed 1 (45 pairs), mismatch % / mean error mm:

=====================================================  =========  =======  ==================
pipeline                                                mismatch   mean     cells below paper
=====================================================  =========  =======  ==================
similarity + snap to closest (peer a)                   ~7         ~3.5     --
rigid G_m + structural matching (previous default)      6.6        3.66     6/13 (seed 0, 3 subj.)
deformation only, carried landmarks snapped             0.59       1.98     13/13
deformation + structural matching (default)             0.59       1.99     13/13
=====================================================  =========  =======  ==================

* Final, seed 0, the paper's 30 subjects (383 pairs; bench/results/landmarks.json): ours
  0.46 % / 1.80 mm, 1.37 s per ~55k-vertex scan (max 1.87 s), 13/13 cells below the paper
  (II surprise 0.8 % vs 10 %); deformation only 0.44 % / 1.75 mm, 13/13; snap 7.51 % /
  3.73 mm, 5/13; nricp_amberg 10.7 % / 4.79 mm on 4 pairs (ours 0.98 % / 1.16 mm there), 24-36 s
  per scan. Worst landmarks: the jaw contour across people (III, 4.5-5.6 mm) and the nose
  bridge sides / mouth corners (II, ~3 mm). Before the lip-seam cut and the jaw start (10
  subjects): 1.27 % / 1.97 mm and II surprise 10.5 %. Real case template -> james (no colour on
  the template: d_A = d_HK): 8.01 mm mean, 26.5 % mismatch; the 51 inner points 4.81 mm, 5.9 %
  (deformation only 4.49 mm, 13.7 %; snap 4.16 mm, 11.8 %; nricp 4.03 mm, 9.8 %): fewest
  mismatches, not the lowest mean; the jaw contour (16-18 mm from its namesakes, 8.6-10 mm from
  james's contour polyline, for every method), outer brows and nose tip dominate, where the two
  files' annotations disagree.
* The structural stage on top of the deformation is about neutral on these synthetic faces
  (outer lips and eyes gain 0.1 mm, inner lips lose 0.1-0.3 mm); with gate 6 mm and prior 0.1:
  0.79 % / 2.08 mm; with lam 0.25: 0.71 % / 2.08 mm. It is kept as the paper's method, as what
  the correction tool's pinned re-matching uses, and for real scans whose colour (brows, lips)
  disagrees with their shape.
* Appearance (seed 1, 6 subjects): ``"point"`` 0.40 % / 1.80 mm, ``"patch"`` 0.40 % / 1.78 mm
  (brows 2.18 -> 2.12, nose 1.10 -> 1.03 mm); patch with prior 0.1: 0.32 % / 1.77 mm (brows
  1.92, jaw 2.65 -> 2.80); patch with gate 12 mm, prior 0.05, lam 0.75: 1.12 % / 2.02 mm (outer
  lips 1.89 -> 1.74 and brows -> 1.99, but jaw 3.68, inner lips 2.80: the untextured points
  drift). That wide setting is what finds mouth corners the deformation slid 10-14 mm along the
  lip crease (seed 3, s00 -> s01: 14.1 / 10.8 mm -> 1.3 / 0.2 mm); a per-landmark trust in the
  texture (wide gate where the patch is distinctive) is the next step, not done. Without colour
  (``use_color=False``, d_A = d_HK, as for the menpo3d template): 0.45 % / 1.83 mm (prior 1.0:
  0.43 % / 1.82 mm) against 0.37 % / 1.76 mm for the deformation's landmarks alone.
* Deformation: 2 iterations per stage measured as good as 3 (1.98 vs 2.06 mm) at 2/3 of the
  cost; two softer final stages (0.3, 0.1) let an opened jaw separate the lips: protocol II
  surprise + joy, 6 subjects of seed 1, deformation alone 3.66 % / 2.37 mm -> 2.55 % / 2.20 mm
  (nodes 7 mm apart instead of 10: 5.41 % / 2.66 mm, worse); the input -> model pairs are what lets an opened jaw pull the model's chin (protocol II
  surprise 16.1 % -> 1.9 % mismatch); using off-surface model landmarks as they are rather than
  snapping them onto the model took the jaw contour from 6.6 to 3.2 mm mean error.
* Time, 60k-vertex model and input: ~1.5 s CPU (similarity 0.55 s, deformation 0.35 s,
  attributes 0.2 s, candidates 0.1 s, matching 0.2 s); 3.96 s before (curvature over whole
  crops, candidates on the whole crop, exact closest points in every ICP iteration).
* Geometry-only pairs (no colour on one side: the menpo3d template, the MeshMonk demo face):
  d_A is d_HK alone, and a curvature class is shared by a whole crease or ridge, so it slides
  inner points along it. Those pairs give the inner landmarks (not jaw, not brows) a prior of
  2.0 (``shape_prior_weight``) instead of 0.3; the jaw and brows keep 0.3 (with 2.0 the real jaw
  loses 0.5-0.8 mm and the tuning brows 0.1 mm). Measured (seed 1, 3 subjects, 32 pairs,
  ``use_color=False``): 0.35 % / 1.84 mm -> 0.35 % / 1.82 mm (nose 1.08 -> 1.06, eyes 1.38 ->
  1.36, mouth 1.63 -> 1.58 mm, jaw 2.99 and brows 2.26 unchanged); template -> james 7.94 /
  4.82 mm (68 / 51 inner) -> 7.63 / 4.42 mm (eyes 2.58 -> 1.91, nose 4.59 -> 4.20, mouth 3.74
  -> 3.30 mm; jaw 17.3, brows 9.9, jaw to james's contour 9.7 mm unchanged); james -> MeshMonk
  demo face unchanged (2.85 mm over its 5 points). 1.0: 7.80 / 4.48 mm on james; 4.0 and 8.0:
  the same as 2.0 (the deformation's position, to the candidates' 3 mm spacing). Textured pairs
  are not affected.
* Tried for the real pairs and not kept (same session, same sets):
  - Per-landmark texture trust (a distinct NCC peak, >= 0.85 and >= 0.2 above the best match
    3 mm away, for a template with contrast >= 0.5, joins that landmark's candidates with a
    10 mm gate and prior 0.05): fires on 2-8 landmarks per pair (eye and mouth corners, nose
    tip); tuning set 0.41 % / 1.81 mm -> 0.41 % / 1.82 mm (every group within 0.01 mm). No
    real pair has colour on both sides, so it cannot be checked on a real scan here.
  - Wider gate with a weaker prior on the geometry-only real pair (gate 8 mm, prior 0.1):
    8.48 / 5.33 mm; prior 0.1 alone 8.16 / 5.07; lam 0.25: 7.77 / 4.52; curvature radius 6 mm:
    8.13 / 4.75; no refinement: 8.14 / 5.07 (demo 3.90 mm). With the geometry-only prior in
    place: gate 5 / 6 / 8 / 10 mm on james 7.66 / 7.48 / 7.69 / 7.85 mm (jaw 17.3 / 16.8 / 17.7
    / 18.2; not monotonic), gate 6 on the tuning set 0.35 % / 1.83 mm (brows 2.26 -> 2.29):
    not kept; refinement radius 7 mm 7.67 / 4.37 (jaw 17.6); curvature radius 14 mm 7.74 / 4.47;
    lam_s 0.25 no change. The demo face's 5 points stay at 2.85 mm in every one of these.
  - Jaw points slid to the occluding contour of the frontal view (closest input vertex within
    10-20 mm whose normal faces forward by <= 0.0-0.3): james's jaw 17.3 -> 16.9-17.8 mm, jaw
    to contour 9.7 -> 8.3-10.3 mm. Not kept: the three annotation sources put the jaw at
    different heights on the mandible (mean normal . forward at the jaw points: template 0.31,
    james 0.17, ICT ground truth 0.4-0.8, the chin's normal . up -0.55 / -0.91 / -0.77), so a
    silhouette rule that moves towards james's convention moves away from ICT's. The jaw and
    the outer brows of template -> james (points 1-3 and 10-14 19-30 mm off, found 10-23 mm
    behind and 5-19 mm above james's, point 26 21 mm) are where the two files' conventions
    differ; snap and NICP peers are as far off there.

2-D detector (``detector="auto"`` / ``"dlib"`` / ``"dlib-ibug"``, :mod:`facereg.landmarks.detect2d`)
-----------------------------------------------------------------------------------------------
A plausible result is fused with dlib's iBUG-68 detector run on renders of the input seen from the
run's frontal direction (the structural matching stays the method; the detector is a second
opinion). ``"dlib"`` (and ``"auto"`` when ``facereg[detector]`` is installed; ``facereg landmark``'s
default) keeps the model's landmark convention: the detector is first run on the model itself
and a point fuses only where it reproduced the model's own landmark within 3 mm (after that
offset; brows halfway, the rest 0.3 of the way); ``"dlib-ibug"`` follows the detector's iBUG 300-W
image convention (brows replaced, the rest halfway, no calibration), for scans annotated that way.
Measured (template -> james 68 / inner 51 mm, james -> demo face 5 points, the widened
``--quick`` set of 45 pairs, mean mm / mismatch %; 1.0 mm renders, three views): structural
6.95 / 4.37, 3.46, 1.83 / 0.31; ``"dlib"`` 4.83 / 2.78, 3.09, 1.83 / 0.31; ``"dlib-ibug"`` 4.32 /
2.36, 2.29, 2.75 / 3.29 (other render settings gave ``"dlib"`` 4.90-5.07 / 2.80-2.97 on james:
the margin under 5 mm is within that spread). The detector's model excludes commercial use. Replacing instead of
fusing, only where the two disagree by more than 4-12 mm, only where the structural confidence
is low, or pinning the detector's jaw and brows and re-running the matching were all measured
worse on one of the three sets (numbers in :mod:`facereg.landmarks.detect2d`).

Unseen model landmarks (a model scan that did not see its far side)
-------------------------------------------------------------------
Where the widened database's mismatches came from (bench/landmarks_wide_analysis.py, session 7;
137 pairs = every third of the 409, seed 0): 1.66 % / 2.34 mm; the jaw contour held 75 of the 97
mismatches, the mouth corners of joy 18; 67 of the 97 were landmarks the *model's* scanner had not
seen (off the model surface, 967 of the 5841 counted points: 6.9 % mismatch, 3.8 mm, against 0.6 %
/ 2.05 mm for the seen ones), at the largest pose differences and for profile and shoulders
models; the structural stage moved the mean by +0.1 mm over the deformation's P0 and no mismatch
either way, and the found ``visible`` flag was false for 30 of them (7.5 mm). Those landmarks have
no model surface for the deformation to fit, so the field only extrapolates them. Before the
search, :func:`facereg.landmarks.symmetry.complete_by_symmetry` adds to such a model the mirror
image (across the symmetry plane of its left/right landmark pairs) of its triangles within 15 mm
of those landmarks whose partner it saw, where the mirror falls on no model surface; they are
then on surface and matched like the others (landmarks whose partner it did not see either, e.g.
under the chin, are left as they were: mirroring within 30 mm of every landmark put some of those
on a mirrored neck, 15 mm off). Measured, before / after:

* The full 409 pairs (bench/results/landmarks_wide_full_s6.json / _s7.json): 0 / 0 catastrophic,
  refused 6.8 -> 2.9 % (28 -> 12 pairs; 4 newly refused, 20 now found), mismatch 2.03 -> 0.85 %,
  mean 2.28 -> 2.08 mm; NME over the 377 pairs returned by both 2.55 -> 2.34 %; 70-180 deg
  6.10 % / 2.94 mm (39.7 % refused) -> 1.1 % / 2.26 mm (8.6 % refused), 40-70 deg 2.64 % / 2.44
  -> 1.0 % / 2.16 mm; input profile 2.01 % / 2.45 -> 1.5 % / 2.39 mm.
* Every third pair (137; the 129 returned by both; per landmark): 1.64 % / 2.33 mm -> 1.03 % /
  2.17 mm; jaw 6.80 % / 3.66 -> 4.28 % / 3.32 mm, mouth 1.14 % / 2.33 -> 0.54 % / 2.17, eyes 1.82
  -> 1.66 mm, brows 2.37 -> 2.21, nose 1.40 -> 1.40; the unseen landmarks 6.94 % / 3.79 -> 3.21 %
  / 3.11 mm, the seen ones 0.58 % / 2.04 -> 0.60 % / 1.99 mm; profile models 3.08 % / 2.78 ->
  1.44 % / 2.21 mm. Left: the jaw contour (46 of the 60 mismatches), mostly points neither side
  of the model saw, and joy's mouth corners.
* Quick set (45 pairs, the 43 returned by both): 3.26 % / 2.30 -> 0.95 % / 2.01 mm, 70-180 deg
  12.4 % -> 0.3 %, eyes 5.3 % -> 0, brows 3.8 % -> 0.

A model whose landmarks are all on its surface (e.g. the real template and james) is used as it
is: template -> james 7.63 / 4.42 mm and james -> MeshMonk demo face
3.46 mm, unchanged.

Mouth corners from the lip colour (an expression's mouth, not the model's)
--------------------------------------------------------------------------
The deformation is point-to-plane: nothing pulls the model's mouth along the skin, so a smile
kept most of the neutral model's width. Widened database, every third pair (seed 0, session 7),
protocol II neutral -> joy: the found mouth 47-57 mm wide against 58-73 mm, the corners 4-13 mm
inside and 1-5 mm below the true ones, the lip points between them compressed in proportion
(outer lip 49 / 50 / 51: 4.4 / 2.3 / 0.1 mm inside); the structural matching (4 mm gate, prior,
edges compared with the deformed model's) leaves them there (P0 and final errors within 0.5 mm).
Where the input has real colour, the lips are redder than the skin (green/red ratio ~0.4 against
~0.75 on the synthetic texture) and the true corner is where that colour ends;
:func:`facereg.landmarks.mouth.lip_colour_corners` moves each corner to the farthest-out
lip-coloured vertex along the corner-to-corner axis within 12 mm, outward only (pressed lips in
anger thin their colour 2-3 mm before the corner: moving inward too took anger's corners from
1.32 to 2.89 mm), and not when the lips are not redder than the skin by 0.12. Measured on the
corners alone, offline on the found landmarks of every third pair (textured inputs, 157
corners): 3.06 mm / 7 mismatches -> 2.18 mm / 0 (joy 5.49 -> 2.50 mm, anger / sadness / disgust
unchanged, surprise 2.03 -> 2.22, fear 2.35 -> 2.78 mm). In the pipeline, before / after:

* Quick set (45 pairs, the 44 returned by both; other groups bit-identical): mouth 0.71 % /
  2.09 -> 0.36 % / 1.94 mm, all 0.98 % / 2.02 -> 0.87 % / 1.98 mm; mouth per expression joy 4.5 %
  / 3.46 -> 2.2 % / 2.65 mm, fear 2.14 -> 1.73, sadness 1.28 -> 1.37, surprise 1.46 -> 1.58 mm,
  the rest unchanged.
* Every third pair (137; 134 returned by both), corners only (before the lip points between
  followed): mouth 0.58 % / 2.19 -> 0.29 % / 2.11 mm, all 1.04 % / 2.19 -> 0.95 % / 2.16 mm. The
  points between following, estimated offline on the pairs whose corners moved (296 points):
  2.91 -> 2.00 mm (joy 3.00 -> 1.96 mm).
* The full 409 pairs (bench/results/landmarks_wide_full_s7.json -> _full_s7_lip.json): 0 / 0
  catastrophic, refused 2.9 / 2.9 % (the same 12 pairs), mismatch 0.85 -> 0.82 %, mean 2.08 ->
  2.06 mm; textured inputs 0.79 % / 2.05 -> 0.7 % / 2.02 mm, untextured unchanged (2.18 mm); snap
  unchanged (15.31 mm). The step costs ~0.02-0.08 s CPU on a 38k-vertex scan.
* The real cases are unchanged (template -> james 7.63 / 4.42 mm, james -> MeshMonk demo face
  3.46 mm: the demo face has no colour, james's corners do not move).
* A corner with no surface under it (the far corner of a turned head) is reset to the deformed
  model afterwards, but its side's lip points had followed its move (7-11 mm on the profile scan
  s21/fear of the 210 database, whose registration then had 538 fold-overs instead of 34): such a
  corner and its side now stay. Quick set: mismatch 0.87 % both, mean 1.981 -> 1.977 mm.
* Left: corners the deformation put 10-24 mm off with a large vertical error (e.g. s10 joy's
  right corner 18 mm low, with its half of the mouth; s02, s16, s26 one corner each) are not
  within reach of this rule; geometry-only inputs keep the deformation's mouth.

Jaw contour from the stiff field (``contour_stage``)
---------------------------------------------------
After the mouth corners, the jaw contour (iBUG 0-16) held most of the mismatches left (quick
set: 14 of 17, 3.27 mm against 1.3-2.0 mm for the other groups), and the deformation, not the
matching, put it there (P0 3.23 mm); across people (protocol III) 4.3 mm against 2.4 mm for one
person. The contour sits on smooth skin: across the contour the surface normal turns by 2-8
degrees over +-4 mm at points 0-4 and 12-16, and the largest curvature within 12 mm across the
contour moves by 3-9 mm (standard deviation over the 28 quick-set scans) relative to the true
point, so no ridge or crease can place it; it is where the face's layout puts it. The final,
soft stages of the field (bending stiffness 1 -> 0.1) fit the model's outline to the input by
closest points, which slide it along the skin; the stiff first stage keeps the model's layout.
Jaw points carried by the field as it was after stage k (0 = similarity and jaw opening alone;
other landmarks unchanged), quick set (45 pairs, the 44 returned; jaw mismatch % / mm, II / III
jaw mm, all mismatch % / mm):

=================  ============  ===========  ===============
field for the jaw  jaw           II / III     all
=================  ============  ===========  ===============
final (stage 6)    3.98 / 3.27   2.35 / 4.34  0.87 / 1.977
after stage 4 (1)  2.84 / 3.13   2.25 / 4.16  0.67 / 1.956
after stage 3 (3)  1.42 / 3.05   2.15 / 4.10  0.41 / 1.942
after stage 2 (10) 1.42 / 2.93   2.09 / 3.91  0.36 / 1.921
after stage 1 (30) 0.85 / 2.80   2.08 / 3.64  0.31 / 1.886
start (stage 0)    0.28 / 2.93   2.27 / 3.70  0.15 / 1.914
=================  ============  ===========  ===============

Stage 1 (default). On the first 12 people of the 32-person database (149 pairs, 147 returned by
both, same refusals): 0.83 % / 2.030 -> 0.24 % / 1.951 mm; jaw 3.67 % / 3.25 -> 0.48 % / 2.81 mm
(II 2.26 -> 1.99, III 4.18 -> 3.57 mm), the other groups within 0.01 mm; input framing face 1.85
-> 1.80, head 1.90 -> 1.87, shoulders 2.15 -> 2.03, profile 2.33 -> 2.19 mm. Every third pair
of the 409 (137, all 32 people; the analysis set of session 7): refused 3 -> 1 (s14 neutral ->
joy and s00 -> s17 sadness now returned, 1.88 / 2.81 mm); on the 134 returned by both 0.94 % /
2.122 -> 0.45 % / 2.101 mm (jaw 4.21 % / 3.33 -> 1.59 % / 3.18 mm, II jaw 2.18 -> 1.95, III
4.34 -> 4.27 mm; the other groups within 0.03 mm): a smaller gain in the mean than on the
first 12 people. Real cases:
template -> james 7.63 / 4.42 -> 6.95 / 4.37 mm (68 / inner 51; jaw 17.27 -> 14.68, brows 9.88
-> 9.63 mm through the edges to the jaw), james -> MeshMonk demo face 3.46 mm unchanged
(template -> james by the stage of the jaw: 0 / 1 / 2 / 3 / final 6.95 / 6.95 / 7.23 / 7.14 /
7.63 mm). Not kept: the whole field stopped after stage 4 (all landmarks: eyes 1.40 -> 1.45 mm);
the brows by stage 1 too (brows 1.98 -> 2.19 mm); the eyes (1.41 -> 1.75 mm); the nose (quick set
nose 1.27 -> 1.10 mm, all 1.886 -> 1.860 mm, but template -> james nose 4.20 -> 5.71 mm and james
-> demo face 3.46 -> 3.8 mm: real noses depart from the model's layout more than the synthetic
people's); the mean of stages 0 and 1 for the jaw (quick set 1.886 -> 1.881 mm,
II jaw 2.08 -> 2.14: within noise); the model's jaw carried by a similarity fitted to the found
landmarks, alone or averaged with the field's (offline on the quick set: 3.41 / 2.83 mm against
the final field's 3.27, II worse, III better); a jaw prior of 1.0 instead of 0.3 (no change: the
matching's +0.07 mm over P0 is not the prior's). On the tests' ICT meshes (the model's face part,
no scanner; 5 pairs, tests/landmarks/synthetic.py) the jaw is mixed: 7.51 -> 8.58, 6.56 -> 7.24,
6.65 -> 6.01, 8.41 -> 7.63, 4.57 -> 4.42 mm.

Refinement: the deformed model's own point (``keep_prior_point``)
---------------------------------------------------------------
Session 8 found the matching ending worse than its own start on the widened synthetic database
(quick set: P0 1.857 mm, final 1.886 mm). Per landmark (bench/landmarks_wide.py's quick set, 44
returned pairs, 1947 seen points; bench/landmarks_match_gain.py: P0, the greedy and the final
positions and the run's own E at P0, at P0's nearest vertex, at the truth and at the final point, all with the
final neighbours):

* The greedy assignment is far worse than P0 (2.43 against 1.86 mm: its candidates are 3 mm
  apart, the nearest to the truth 1.6 mm off on average); the refinement brings it back to 1.89.
* The cost is not what misleads: E at the truth is lower than at the final point for only 17 %
  of the points, and E at P0 itself (on the surface, between vertices) is lower than at the
  final vertex for 98 %. The refinement can only pick input vertices and P0 is none, so every
  landmark is forced to move: on textured pairs (prior 0.3 per 2 mm) to whichever vertex within
  ~1 mm the patch NCC and the curvature class happen to favour (0.76 mm mean move; P0's nearest
  vertex is the final one for 0-5 % of them), on geometry-only pairs (inner prior 2.0) to P0's
  nearest vertex (93-97 %).
* Losses, P0 -> final: textured nose 1.11 -> 1.29, eyes 1.24 -> 1.34, brows 1.86 -> 1.95, jaw
  2.66 -> 2.74 mm (the mouth gains, 2.12 -> 1.93, from the lip-colour corners); geometry-only
  nose 1.18 -> 1.25, eyes 1.45 -> 1.51 mm, the rest within 0.04 mm. By framing the loss is
  largest on the shoulders and profile inputs (1.93 -> 1.96, 2.09 -> 2.19 mm).

On a pair with colour on both sides, each landmark's P0 (when it lies on the input surface, within
5 mm) is therefore one more point of its own refinement: the "no move" option the vertex search
lacked. It is kept where nothing scores lower (96 % of the textured points), and a point whose
texture or structure beats the prior still moves. Quick set, before / after: mean 1.886 ->
1.834 mm, mismatch 0.31 -> 0.31 %, the same 44 returned pairs; textured 1.867 -> 1.774 (nose 1.29
-> 1.11, eyes 1.34 -> 1.22, brows 1.95 -> 1.87, jaw 2.74 -> 2.68, mouth 1.93 -> 1.88 mm),
geometry-only 1.910 mm bit for bit; face 1.748 -> 1.737, head 1.749 -> 1.720, shoulders 1.956 ->
1.865, profile 2.187 -> 2.101 mm. The real cases are geometry-only, unchanged: template -> james
6.95 / 4.37 mm, james -> MeshMonk demo face 3.46 mm. All 409 pairs
(bench/results/landmarks_wide_full_s8.json -> _full_s9.json, ``--no-peers``): 0 / 0 catastrophic,
the same 8 refused, mismatch 0.41 -> 0.45 %, mean 2.024 -> 1.981 mm (NME 2.30 -> 2.25 %); face
1.87 -> 1.85, head 1.95 -> 1.90, shoulders 2.07 -> 2.00, profile 2.32 -> 2.28 mm; textured inputs
-0.06 NME points per pair on average, geometry-only inputs bit for bit. On the tests' ICT pairs
(tests/landmarks/synthetic.py, textured, no scanner) person 0 -> person 0 joy 1.62 -> 1.45 mm,
person 0 -> person 1 2.74 -> 2.84 mm (P0 2.82). Left: the five pairs that got most worse
(NME +0.14 to +0.69 points) are all across people from s00's surprise, joy and fear; in the worst
the lip-colour corner step, now starting elsewhere, went wrong (s00 -> s27 surprise: corner 48 at 2.3 mm after the refinement, 12.4 mm after the lip-colour step, against 1.8
-> 4.5 mm before; the step's lip colour is read around the inner-lip points, which an opened mouth
moves over the mouth's opening; 48 and 60 become mismatches there, 2 of the ~10 more over the
409 pairs; s00 -> s12 fear loses on the brows and eyes instead, 2.05 -> 2.40 and 3.08 -> 3.39 mm).

Geometry-only pairs keep vertices, measured: P0 eligible there too takes every landmark to P0
(quick 1.814 mm, but template -> james 6.95 -> 7.21 mm, demo face 3.46 -> 3.99 mm), and putting
back to P0 only the landmarks that ended on P0's nearest vertex gives quick 1.815 but james 7.07
(nose 4.20 -> 4.90, eyes 1.91 -> 2.05) and the demo face 3.68 mm. The two real scans are coarse
(P0 is 1.7-2.0 mm from its nearest vertex, against ~0.5 mm on the synthetic scans); a likely
reason (not measured) is that on a coarse ridge or tip the vertices lie on the true surface while
the flat triangles between them cut inside it. Also not kept (offline on the same
dumps, choosing per landmark between P0 and the final vertex): the confidence ``1 - E_best /
E_alt`` above 0.2-0.8 (quick 1.856-1.879 mm, james 7.11-7.22, demo 3.46-4.06 mm: no threshold
keeps both real cases); a patch or curvature gain of the final vertex over P0 (d_A(P0) - d_A >
0-0.2; quick 1.838-1.848, james 7.00-7.09, demo 3.52-3.99 mm). Running the refinement to
convergence instead of two sweeps changes nothing (bit for bit on the real cases).

Choices where the paper is vague
--------------------------------
* ``order``: ``"best-first"`` (default; the paper's "select the lowest cost matching"),
  ``"confident-first"`` (largest gap between a landmark's best candidate and its best candidate
  more than 5 mm away), ``"fixed"`` (model order). Measured on the rigid pipeline: best-first
  gave 2.8/4.4/5.2/4.6 mm on four ICT pairs against 3.5/6.8/4.9/4.9 mm for confident-first.
* G_d update (``propagate``): assigned points replace model points; unassigned ones follow the
  assigned displacements by Shepard interpolation with Gaussian weights of `propagate_sigma_mm`
  plus a weight of 0.05 on "no displacement" (``"shepard"``, default) or stay at P0 (``"none"``).
* C_A (``c_a``): ``"auto"``: per attribute, the median distance from the model landmarks'
  attributes to those of all input candidates (d = 1 is "as unlike as a random point"); or a
  number used for both.
* C_S (``c_s``): ``"edge"``: the model edge's own length (relative length change); or mm.
* Gating: candidates within `gate_radius_mm` (4 mm) of the landmark's current G_d position. With
  the rigid G_m a wide gate (12 mm) was needed and let appearance pull points onto look-alike
  skin; after the deformation P0 is within ~2 mm of the truth on average, so a tight gate plus
  the prior (0.3 per 2 mm from P0) keeps the appearance term local: without the prior the
  structural stage doubled the deformation's error on a same-person pair (1.7 -> 3.2 mm), since
  eq. 4's angle term is quadratic in a sideways shift and its length term does not see one.
  A landmark with no candidate in its gate takes the closest input surface point to its G_d
  position.
* Pinned landmarks (``pinned``: Landmarks on the input, a subset by name) keep their positions
  exactly, start assigned, anchor the deformation field (30 samples' weight each), drive G_d, and
  with three or more also give the similarity pre-alignment's start.

A landmark is *visible* when the deformed model puts it within 5 mm of the input surface, its
closest input vertex is not on a border farther than 2 mm (a hole or the scan's edge), and the
input's normal there is within 60 degrees of the deformed model's normal at the landmark (both
mean vertex normals over a 3 mm ball; the model's turned by the deformation field; not tested
for the inner lips, nor for model landmarks off the model's surface): an invisible one keeps the
deformed model's position (extras ``visible``), not a border point nor another side of the head.

The normal test, measured (widened database seed 0, 12 pairs neutral -> expression of subjects
s04-s09 and s29: 8 profile inputs + s29 fear, 4 face/head inputs; 684 landmarks within 5 mm,
545 of them within 3 mm of the truth, 12 more than 10 mm off, i.e. on the wrong surface; and 5
frontal ICT face pairs, tests/landmarks/synthetic.py):

====================================  ============  ==========  ==============  ===========
normals, bound                         frontal lost  good lost   of them truly   > 10 mm off
                                       (5 pairs)     (of 545)    seen (truth)    caught (12)
====================================  ============  ==========  ==============  ===========
closest triangle / vertex, 60 deg      3-4 / pair    42          13              8
3 mm balls, 45 deg                     0-2 / pair    14          3               4
3 mm balls, 60 deg (kept)              0             9           1               3
3 mm balls, 70 deg                     0             3           0               1
model 3 mm ball, input 1.5 mm, 60 deg  0-1 / pair    11          2               4
====================================  ============  ==========  ==============  ===========

The unsmoothed normals catch most wrong-surface points but turn round at the eyelids' and lips'
folds on a frontal face (120-170 degrees between model and input 1 mm apart); 3 mm balls keep all
68 frontal points at 60 degrees and still drop the nose-side snaps that face sideways. An opened
mouth turns the inner lips' surface by up to 155 degrees from a closed model mouth (measured on
surprise, 2-4 of them lost per pair with any smoothing), hence their exemption. On those 12
pairs the accepted runs, refusals (s07 anger, catastrophic; s29 fear, right at 2.0 mm but 0.16
from the model's configuration through its far-side eye snapped 29-33 mm off at 30-70
degrees: not caught) and mean errors are unchanged (1.593 -> 1.594 mm over the truly seen
points). The snapped distance does not separate either (95th percentile 2.6 mm for the points
within 3 mm of the truth, 3.4 mm for those 10 mm off): its bound stays 5 mm. bench/landmarks_wide.py
--subjects 4 --no-peers --no-real (45 pairs), before / after: the same 2 refused (s03 neutral ->
joy, s00 -> s01 sadness), 0 catastrophic, 3.26 % / 2.30 mm both; 6 pairs' NME moved by <= 0.03.

Re-running with other pins (the correction tool): the costs of two runs are not comparable (other
pins, another deformed model P0). :func:`score_landmarks` scores any positions under one run's
own terms (the run's :class:`LandmarkScoring`), and :func:`keep_better` lets an unpinned
landmark take the re-run's position only where that scores lower than where it was, with its
neighbours where the merge leaves them; the others keep their positions bit for bit. On
ICT person 2 (joy, 15 deg yaw) from person 5 with the upper lip's middle pinned at its truth:
11 unpinned points change in the re-run, 10 move, mean error 3.26 -> 3.25 mm (the re-run alone
3.28 mm); with the jaw carried by the stiff stage (``contour_stage=1``) 8 change, 8 move, 3.50 ->
3.50 mm (pinning the inner lip's 61 instead: 20 change, 11 move).

Confidence is ``1 - E_best / E_alt`` with E_alt the best cost more than 5 mm from the chosen
point (1 for pinned landmarks): low values mark ambiguous landmarks for the correction tool.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facereg import geometry
from facereg.errors import LandmarkFitError, UntrustedResultError
from facereg.io.landmarks import Landmarks
from facereg.landmarks.align import Alignment, align_model, deform_model, in_box, landmark_sides
from facereg.landmarks.graph import graph_edges, neighbor_lists
from facereg.mesh import FaceMesh

ORDERS = ("confident-first", "best-first", "fixed")
PROPAGATIONS = ("shepard", "none")
APPEARANCES = ("patch", "point")
DETECTORS = ("auto", "none", "dlib", "dlib-ibug")
_ALT_DISTANCE_MM = 5.0
_SHEPARD_PRIOR = 0.05
_ON_SURFACE_MM = 2.0      # a model landmark farther from the model surface is "off the surface"
_PROJECT_MM = 5.0         # deformed landmarks this close to the input are put on its surface
_BORDER_MM = 2.0          # ... unless their closest input point is a border vertex farther than this
_NORMAL_AGREE_DEG = 60.0  # ... and the input's normal there within this of the deformed model's
_NORMAL_RADIUS_MM = 3.0   # ... both averaged over this ball
_NORMAL_FREE_PREFIXES = ("lip_inner_",)   # ... except in the mouth's opening (see the module docstring)


class MatchResult(NamedTuple):
    landmarks: Landmarks                 # on the input: positions mm, vertex_index, extras
    alignment: Alignment                 # model -> input pre-alignment
    initial_positions: NDArray[np.float64]   # (k, 3) model landmarks after pre-alignment (G_m)
    greedy_positions: NDArray[np.float64]    # (k, 3) after the greedy assignment, before refinement
    candidate_points: NDArray[np.float64]    # (c, 3) the input candidates used
    edges: NDArray[np.int64]             # (e, 2) the graph's edges
    order: NDArray[np.int64]             # (k,) landmark indices in assignment order (pinned first)
    plausibility: object = None          # facereg.landmarks.plausibility.Plausibility of the run
    tried: int = 1                       # alignment hypotheses tried
    scoring: object = None               # LandmarkScoring: this run's E for any positions (score_landmarks)


class _Implausible(Exception):
    """A run given up before its end (the reason, one clause, is the message)."""


class _Attributes(NamedTuple):
    color: NDArray | None    # (n, 3) normalised colour per crop vertex, or None
    hk: NDArray              # (n, 2) mu_HK per crop vertex
    curvatures: object       # the Curvatures behind mu_HK


def crop_mesh(mesh: FaceMesh, vertex_mask: NDArray) -> tuple[FaceMesh, NDArray[np.int64]]:
    """Sub-mesh of the faces whose three vertices are in `vertex_mask`; returns it and the
    original index (n_sub,) of each of its vertices."""
    face_keep = geometry.corner_all(vertex_mask, mesh.faces)
    faces = mesh.faces[face_keep]
    used = np.zeros(mesh.vertex_count, dtype=bool)   # np.unique(faces) without its sort
    used[faces.ravel()] = True
    used = np.flatnonzero(used)
    remap = np.full(mesh.vertex_count, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    sub = FaceMesh(
        vertices=mesh.vertices[used], faces=remap[faces],
        uv=mesh.uv, face_uv=None if mesh.face_uv is None else mesh.face_uv[face_keep],
        texture=mesh.texture,
        vertex_colors=None if mesh.vertex_colors is None else mesh.vertex_colors[used],
        colors_are_false=mesh.colors_are_false, source_unit=mesh.source_unit, name=mesh.name)
    return sub, used


def closest_points_near(mesh: FaceMesh, points: NDArray):
    """``mesh.closest_points(points)`` for a few points (k, 3), bit for bit, without building the
    AABB tree of the whole mesh (most of a scan's cost for 68 queries).

    A query's closest point lies in a triangle, within that triangle's longest edge of each of its
    corners, so it is in a triangle with a vertex within (nearest-vertex distance + longest edge)
    of the query. The few triangles with an edge longer than 4 x the median (across depth jumps)
    are always candidates; the others are found by one kd-tree ball query; the exact query runs on
    the candidates. Falls back to the mesh's own tree when it exists or the candidates are many.
    """
    from facereg._imports import import_igl
    from facereg.landmarks.memo import memoised
    from facereg.mesh import ClosestPoints

    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if "_aabb" in mesh.__dict__ or len(points) == 0 or mesh.face_count < 1000:
        return mesh.closest_points(points)
    long_faces, bound = memoised(mesh, "near-query-bound", lambda: _long_faces(mesh))
    nearest = mesh.kdtree.query(points)[0]
    groups = mesh.kdtree.query_ball_point(points, nearest + bound * (1.0 + 1e-9) + 1e-9)
    near = np.zeros(mesh.vertex_count, dtype=bool)
    near[np.concatenate([np.asarray(g, dtype=np.int64) for g in groups])] = True
    candidates = np.flatnonzero(geometry.corner_any(near, mesh.faces) | long_faces)
    if len(candidates) > mesh.face_count // 3:
        return mesh.closest_points(points)
    sq, face_index, closest = import_igl().point_mesh_squared_distance(points, mesh.vertices, mesh.faces[candidates])
    face_index = candidates[np.asarray(face_index, dtype=np.int64).ravel()]
    closest = np.asarray(closest).reshape(-1, 3)
    bary = geometry.barycentric_coordinates(closest, mesh.vertices[mesh.faces[face_index]])
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return ClosestPoints(closest, np.sqrt(np.asarray(sq).ravel()), face_index, bary)


class _MovedTree:
    """A kd-tree of points answering queries about the points moved by a rigid motion (the queries
    are moved back by `inverse`; the distances equal the moved tree's to rounding)."""

    def __init__(self, tree, inverse: NDArray):
        self._tree, self._inverse = tree, inverse

    def query(self, points, *args, **kwargs):
        return self._tree.query(self._back(points), *args, **kwargs)

    def query_ball_point(self, points, *args, **kwargs):
        return self._tree.query_ball_point(self._back(points), *args, **kwargs)

    def _back(self, points) -> NDArray[np.float64]:
        points = np.asarray(points, dtype=np.float64)
        return geometry.transform_points(points.reshape(-1, 3), self._inverse).reshape(points.shape)


def _moved_rigidly(mesh: FaceMesh, matrix: NDArray) -> FaceMesh:
    """``mesh.transformed(matrix)`` for a rigid (4, 4) `matrix`, reusing the vertex normals and
    kd-tree `mesh` has built (the alignment did): the normals turned, the tree queried through the
    inverse motion (equal to recomputing both on the moved copy to rounding; ~60 ms per 100k
    vertices saved)."""
    moved = mesh.transformed(matrix)
    if np.linalg.det(np.asarray(matrix)[:3, :3]) <= 0:   # a reflection turns the winding: recompute
        return moved
    if "vertex_normals" in mesh.__dict__:   # a cached_property's slot: as if computed
        moved.__dict__["vertex_normals"] = mesh._freeze(geometry.transform_vectors(mesh.vertex_normals, matrix))
    if "kdtree" in mesh.__dict__:
        moved.__dict__["kdtree"] = _MovedTree(mesh.kdtree, np.linalg.inv(matrix))
    return moved


def _long_faces(mesh: FaceMesh) -> tuple[NDArray[np.bool_], float]:
    """(m,) faces with an edge longer than 4 x the median longest edge, and the longest edge
    (mm) of the others (:func:`closest_points_near`'s search bound; once per mesh)."""
    corners = mesh.vertices[mesh.faces]
    edge = np.sqrt(np.maximum(np.maximum(((corners[:, 0] - corners[:, 1]) ** 2).sum(axis=1),
                                         ((corners[:, 1] - corners[:, 2]) ** 2).sum(axis=1)),
                              ((corners[:, 2] - corners[:, 0]) ** 2).sum(axis=1)))
    long_faces = edge > 4.0 * float(np.median(edge))
    return long_faces, float(edge[~long_faces].max()) if (~long_faces).any() else 0.0


def _attributes(mesh: FaceMesh, *, curvature_radius_mm: float, use_color: bool, color_space: str,
                normalize_mask: NDArray, color_normalize: bool, where: NDArray | None = None) -> _Attributes:
    """mu_UV and mu_HK per vertex of `mesh` (curvature only at the `where` vertices, if given)."""
    from facereg.attributes import hk_attribute, principal_curvatures

    curvatures = principal_curvatures(mesh.vertices, mesh.faces, radius_mm=curvature_radius_mm,
                                      vertex_mask=where)
    hk = hk_attribute(curvatures.H, curvatures.K)
    color = (_colors(mesh, color_space=color_space, normalize_mask=normalize_mask, color_normalize=color_normalize)
             if use_color else None)
    return _Attributes(color, hk, curvatures)


def _colors(mesh: FaceMesh, *, color_space: str, normalize_mask: NDArray, color_normalize: bool) -> NDArray:
    """mu_UV per vertex of `mesh` (z-scored over `normalize_mask` when `color_normalize`)."""
    from facereg.attributes import vertex_colors

    from facereg.landmarks.memo import memoised

    # (once per mesh object: the mouth-corner step reads the crop's RGB colours too)
    color = memoised(mesh, f"vertex-colors:{color_space}", lambda: vertex_colors(mesh, space=color_space))
    if color is not None and color_normalize:
        reference = color[normalize_mask] if normalize_mask.sum() >= 10 else color
        color = (color - reference.mean(axis=0)) / np.maximum(reference.std(axis=0), 1e-3)
    return color


def _model_colors(model_mesh: FaceMesh, model_crop: FaceMesh, distance: NDArray, crop_key: str, *,
                  color_space: str, color_normalize: bool) -> NDArray:
    """:func:`_colors` of the model's crop from :func:`_model_crop` (`distance` its vertices'
    distances to the anchors, `crop_key` naming its margin, radius and anchors): depends only on
    the model, memoised (on disk with a cached model)."""
    from facereg.landmarks.memo import memoised

    def compute():
        return _colors(model_crop, color_space=color_space, normalize_mask=distance <= 15.0,
                       color_normalize=color_normalize)

    if model_crop.color_kind not in ("texture", "vertex"):   # no real colour: nothing to keep
        return compute()
    return memoised(model_mesh, f"crop-colors:{crop_key}:{color_space}:{color_normalize!r}", compute)


def _model_crop(model_mesh: FaceMesh, anchors: NDArray, *, margin: float, curvature_radius_mm: float):
    """The model's crop within `margin` of `anchors` (its landmarks on its surface), its vertices'
    original indices and distances to the anchors, and mu_HK at the crop vertices within 3 mm of
    them (elsewhere 0: never read). Depends only on the model: memoised (and kept on disk with a
    model from :func:`facereg.landmarks.memo.load_model`)."""
    from facereg.landmarks.memo import memoised, points_key

    def compute():
        model_near = cKDTree(anchors).query(model_mesh.vertices, distance_upper_bound=margin)[0]
        crop, index = crop_mesh(model_mesh, np.isfinite(model_near))
        distance = model_near[index]   # every crop vertex is within the margin
        hk = _attributes(crop, curvature_radius_mm=curvature_radius_mm, use_color=False, color_space="rgb",
                         normalize_mask=distance <= 15.0, color_normalize=False, where=distance <= 3.0).hk
        return np.isfinite(model_near), distance, hk

    inside, distance, hk = memoised(model_mesh, f"crop:{margin!r}:{curvature_radius_mm!r}:{points_key(anchors)}",
                                    compute)
    crop, index = crop_mesh(model_mesh, inside)
    return crop, index, distance, hk


def _pinned_index(pinned: Landmarks | None, names: tuple[str, ...]) -> tuple[NDArray, NDArray]:
    """Indices into `names` of the pinned landmarks and their positions (p, 3)."""
    if pinned is None:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    mask = np.asarray(pinned.pinned, dtype=bool)
    if not mask.any():   # a file of fixed points without flags: all of them are pinned
        mask = np.ones(len(pinned.names), dtype=bool)
    unknown = [n for n, m in zip(pinned.names, mask) if m and n not in names]
    if unknown:
        raise LandmarkFitError(f"pinned landmarks {unknown[:5]} are not among the model's landmarks; "
                               "use the model's landmark names")
    index = np.array([names.index(n) for n, m in zip(pinned.names, mask) if m], dtype=np.int64)
    return index, np.asarray(pinned.positions, dtype=np.float64)[mask]


class _Costs:
    """Vectorised E (eq. 1) for many (landmark, point) pairs given the current G_d."""

    def __init__(self, *, model_positions, neighbors, model_color, model_hk, lam, lam_a, lam_s,
                 c_uv, c_hk, c_s, prior_weight=0.0, prior_mm=2.0, patches=None):
        self.p0 = model_positions
        self.patches = patches
        self.prior_weight, self.prior_mm = prior_weight, prior_mm
        k = len(model_positions)
        degree = max(1, max(len(n) for n in neighbors))
        self.nbr = np.zeros((k, degree), dtype=np.int64)
        self.nbr_mask = np.zeros((k, degree), dtype=bool)
        for i, n in enumerate(neighbors):
            self.nbr[i, :len(n)] = n
            self.nbr_mask[i, :len(n)] = True
        self.model_edges = model_positions[self.nbr] - model_positions[:, None, :]   # (k, deg, 3)
        self.model_length = np.linalg.norm(self.model_edges, axis=2)
        self.model_color, self.model_hk = model_color, model_hk
        self.lam, self.lam_a, self.lam_s = lam, lam_a, lam_s
        self.c_uv, self.c_hk, self.c_s = c_uv, c_hk, c_s

    def appearance(self, landmark: NDArray, points: NDArray, color: NDArray | None, hk: NDArray) -> NDArray:
        d_hk = np.linalg.norm(self.model_hk[landmark] - hk, axis=1) / self.c_hk
        if self.patches is not None:
            d_uv = self.patches.d_uv(landmark, points) / self.c_uv
        elif color is None or self.model_color is None:
            return d_hk
        else:
            d_uv = np.linalg.norm(self.model_color[landmark] - color, axis=1) / self.c_uv
        return self.lam_a * d_uv + (1.0 - self.lam_a) * d_hk

    def structure(self, landmark: NDArray, points: NDArray, deformed: NDArray) -> NDArray:
        v1 = self.model_edges[landmark]                                  # (p, deg, 3)
        v2 = deformed[self.nbr[landmark]] - points[:, None, :]
        len1, len2 = self.model_length[landmark], np.linalg.norm(v2, axis=2)
        cos = np.einsum("pdj,pdj->pd", v1, v2) / np.maximum(len1 * len2, 1e-12)
        d_ang = np.abs(cos - 1.0) / 2.0
        scale = np.maximum(len1, 1e-6) if self.c_s == "edge" else float(self.c_s)
        d_mod = np.abs(len1 - len2) / scale
        cost = self.lam_s * d_ang + (1.0 - self.lam_s) * d_mod
        mask = self.nbr_mask[landmark]
        return (cost * mask).sum(axis=1) / np.maximum(mask.sum(axis=1), 1)

    def total(self, landmark, points, color, hk, deformed) -> tuple[NDArray, NDArray, NDArray]:
        d_a = self.appearance(landmark, points, color, hk)
        d_s = self.structure(landmark, points, deformed)
        lam = self.lam[landmark]
        total = lam * d_a + (1.0 - lam) * d_s
        weight = np.broadcast_to(np.asarray(self.prior_weight, dtype=np.float64), (len(self.p0),))[landmark]
        if (weight > 0).any():
            total = total + weight * np.linalg.norm(points - self.p0[landmark], axis=1) / self.prior_mm
        return total, d_a, d_s


_CONTOUR_PREFIXES = ("jaw_",)   # carried by the stiff stage of the field (``contour_stage``)
_FREE_PREFIXES = ("jaw_", "brow_")   # outline landmarks: the structure, not the prior, places them


def _prior_weights(names, prior_weight: float, shape_prior_weight: float | None) -> NDArray[np.float64]:
    """(k,) weight of the prior term per landmark: `shape_prior_weight` for the inner landmarks
    when given (geometry-only pairs), `prior_weight` elsewhere."""
    weights = np.full(len(names), float(prior_weight))
    if shape_prior_weight is not None:
        inner = np.array([not name.startswith(_FREE_PREFIXES) for name in names], dtype=bool)
        weights[inner] = float(shape_prior_weight)
    return weights


def _propagate(p0: NDArray, assigned: NDArray, positions: NDArray, *, mode: str, sigma_mm: float
               ) -> NDArray[np.float64]:
    """G_d: assigned landmarks at their positions, the others moved by interpolated displacements."""
    deformed = p0.copy()
    deformed[assigned] = positions[assigned]
    if mode == "none" or not assigned.any():
        return deformed
    free = ~assigned
    displacement = positions[assigned] - p0[assigned]
    squared = ((p0[free][:, None, :] - p0[assigned][None, :, :]) ** 2).sum(axis=2)
    weight = np.exp(-squared / (2.0 * sigma_mm ** 2))
    deformed[free] = p0[free] + weight @ displacement / (_SHEPARD_PRIOR + weight.sum(axis=1, keepdims=True))
    return deformed


HINT_NAMES = ("eye_right_3", "eye_left_0", "nose_bridge_3")   # iBUG 39, 42, 30
UNTRUSTED_ADVICE = ("give the start with --hint 'x,y,z;x,y,z;x,y,z' (right inner eye corner; left inner eye "
                    "corner; nose tip, mm on the input) or mark the points with `facereg correct`")


def require_plausible(result: MatchResult, *, path=None) -> MatchResult:
    """`result` itself when its face is plausible, else UntrustedResultError (the CLI's exit 3).

    :func:`match_landmarks` returns implausible results flagged (``result.plausibility``) so that
    evaluations and the correction tool can still look at them; whoever hands landmarks to a user or
    to a later step calls this first.
    """
    verdict = result.plausibility
    if not verdict.plausible:
        raise UntrustedResultError(f"no plausible face found after {result.tried} alignment(s) "
                                   f"({verdict.reason}); nothing written: {UNTRUSTED_ADVICE}", path=path)
    return result


def match_landmarks(model_mesh: FaceMesh, model_landmarks: Landmarks, input_mesh: FaceMesh, *,
                    pinned: Landmarks | None = None, alignment: Alignment | None = None,
                    hint: ArrayLike | None = None, hypotheses: int = 5, global_init: bool = True,
                    detector: str = "none", **options) -> MatchResult:
    """Find the model's landmarks on the input scan by structural graph matching (paper III-A),
    checking that the result is a plausible face.

    The pre-alignment's distinct starts (:func:`facereg.landmarks.align.align_hypotheses`) are
    tried best first: each is refined, matched and checked
    (:func:`facereg.landmarks.plausibility.check`); the first plausible run is returned, or, when
    none of `hypotheses` is, the one with the best fit, flagged ``plausibility.plausible = False``
    (the CLI then exits 3 and writes nothing).

    Parameters
    ----------
    model_mesh, model_landmarks, input_mesh, pinned, alignment
        As for :func:`_match_once` (all its keyword `options` pass through).
    hint : (3, 3) float, optional
        Three points on the input, mm: the subject's right inner eye corner, left inner eye
        corner and nose tip (iBUG 39, 42, 30: :data:`HINT_NAMES`); their similarity fit onto the
        model's landmarks is the only start (no global search).
    hypotheses : int
        Alignment hypotheses tried at most.
    global_init : bool
        Add the pose- and framing-independent starts of :mod:`facereg.landmarks.init`.
    detector : {"none", "auto", "dlib", "dlib-ibug"}
        ``"dlib"``: a plausible result's landmarks are then fused with dlib's 2-D iBUG-68 detector
        run on renders of the input, calibrated on the model (the landmarks keep the model's
        convention); ``"dlib-ibug"``: fused towards the detector's own iBUG 300-W convention
        (:func:`facereg.landmarks.detect2d.fuse_with_detector`; both need ``facereg[detector]``,
        whose model excludes commercial use: DetectorMissingError without it); ``"auto"``:
        ``"dlib"`` when it is installed, else ``"none"``. Default ``"none"`` here (``facereg
        landmark`` defaults to ``"auto"``): see "2-D detector" in the module docstring.

    Returns
    -------
    MatchResult
        With ``plausibility`` and ``tried``; ``landmarks.extras`` also holds ``visible`` (k,).
    """
    from facereg.landmarks.align import align_hypotheses
    from facereg.landmarks.plausibility import MAX_RIGID_SHAPE_DISTANCE, check, fit_reason

    if detector not in DETECTORS:
        raise ValueError(f"detector must be one of {DETECTORS}, got {detector!r}")
    if detector == "auto":
        from facereg.landmarks.detect2d import resolve_detector

        detector = resolve_detector(detector)
    if detector in ("dlib", "dlib-ibug"):   # the structural result first, then the 2-D detector's fusion
        from facereg.landmarks.detect2d import fuse_with_detector, require_detector

        require_detector()
        result = match_landmarks(model_mesh, model_landmarks, input_mesh, pinned=pinned, alignment=alignment,
                                 hint=hint, hypotheses=hypotheses, global_init=global_init, **options)
        if not result.plausibility.plausible:
            return result
        return fuse_with_detector(result, input_mesh, model_mesh=model_mesh, model_landmarks=model_landmarks,
                                  convention="ibug" if detector == "dlib-ibug" else "model")
    from facereg.landmarks.symmetry import complete_by_symmetry

    names = tuple(model_landmarks.names)
    pinned_index, pinned_positions = _pinned_index(pinned, names)
    model_positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    # A model that did not see its far side: that side filled in by its mirror image.
    model_mesh = complete_by_symmetry(model_mesh, names, model_positions)

    def run(fit: Alignment, tried: int, give_up: bool = False) -> MatchResult:
        # the matching moves points by a few mm: give up only well above the final bound
        limit = 1.25 * MAX_RIGID_SHAPE_DISTANCE if give_up else None
        result = _match_once(model_mesh, model_landmarks, input_mesh, pinned=pinned, alignment=fit,
                             give_up_shape_distance=limit, **options)
        verdict = check(model_mesh, model_landmarks, input_mesh, fit, result.landmarks.positions,
                        visible=result.landmarks.extras["visible"])
        return result._replace(plausibility=verdict, tried=tried)

    if alignment is not None:
        return run(alignment, 1)
    pairs = None
    if hint is not None:
        missing = [n for n in HINT_NAMES if n not in names]
        if missing:
            raise LandmarkFitError(f"--hint needs the model landmarks {', '.join(HINT_NAMES)}; the model lacks "
                                   f"{', '.join(missing)}")
        pairs = (model_positions[[names.index(n) for n in HINT_NAMES]],
                 np.asarray(hint, dtype=np.float64).reshape(3, 3))
    elif len(pinned_index) >= 3:
        pairs = (model_positions[pinned_index], pinned_positions)
    if pairs is not None:
        return run(align_model(model_mesh, model_landmarks, input_mesh, pinned_pairs=pairs), 1)
    _tree_soon(input_mesh)
    search = align_hypotheses(model_mesh, model_landmarks, input_mesh, global_init=global_init,
                              count=max(hypotheses, 2))
    results, given_up, plausible = [], [], []
    refined: dict = {}
    queue = list(range(min(hypotheses, len(search))))
    # Refine the runner-up too when the coarse stage could not separate them, and try the better
    # fit first (the other one next: it may be the face when the better fit is a scalp).
    if len(queue) > 1 and search.starts[1][1] < 1.15 * search.starts[0][1]:
        refined = {0: search.refine(0), 1: search.refine(1)}
        if refined[1].score_mm < refined[0].score_mm:
            queue[:2] = [1, 0]
    for attempt, which in enumerate(queue, 1):
        fit = refined[which] if which in refined else search.refine(which)
        # The fit's own evidence first (cheap), then the deformed configuration (before matching).
        reason = fit_reason(model_mesh, model_landmarks, input_mesh, fit)
        if reason:
            given_up.append((fit, which, reason))
            continue
        try:
            result = run(fit, attempt, give_up=True)
        except LandmarkFitError:   # this start put the model where the input has no surface
            continue
        except _Implausible as exc:
            given_up.append((fit, which, str(exc)))
            continue
        if result.plausibility.plausible:
            if not _marginal(result.plausibility):
                return _least_distorted(plausible + [result])._replace(tried=attempt)
            plausible.append(result)   # a face laid upside down can pass too: look at the other starts
            continue
        results.append(result)
    if plausible:
        return _least_distorted(plausible)._replace(tried=len(queue))
    if not results:
        # Every start was given up early: match the best-fitting one to the end, flagged
        # implausible (the correction tool and the evaluations look at it; the CLI exits 3).
        for fit, which, _ in sorted(given_up, key=lambda g: -g[0].inlier_fraction):
            try:
                results.append(run(fit, len(given_up)))
                break
            except LandmarkFitError:
                continue
    if not results:
        raise UntrustedResultError(f"no face found on the scan; {UNTRUSTED_ADVICE}",
                                   path=input_mesh.name or None)
    best = max(results, key=lambda r: r.alignment.inlier_fraction)
    return best._replace(tried=len(queue))


def _tree_soon(mesh: FaceMesh) -> None:
    """Start building `mesh`'s kd-tree on a thread: cKDTree builds without the GIL, and the fine
    alignment first needs it after the coarse search (~0.3 s of other work; the build is ~30 ms
    per 100k vertices). A no-op when the tree exists, the mesh is small or threads are off
    (:func:`facereg.geometry.query_workers`). Whoever asks for the tree meanwhile waits for it
    (the cached property's lock) or, without that lock (Python >= 3.12), builds the same tree."""
    if "kdtree" in mesh.__dict__ or mesh.vertex_count < 20000 or geometry.query_workers(mesh.vertex_count) == 1:
        return
    import threading

    def build() -> None:
        try:
            mesh.kdtree
        except Exception:   # noqa: BLE001 -- the main thread's own request raises it
            pass

    threading.Thread(target=build, name="facereg-kdtree", daemon=True).start()


# A plausible run this close to a refusal bound of plausibility.check (0.13 all, 0.10 rigid) does not
# end the search: the other starts are run and the least distorted plausible run is returned.
# Measured: the widened database's one catastrophic run of the 409 (s31 neutral profile -> s31
# disgust face-only, untextured, 77 deg): starts 0 and 5 laid the model upside down and passed
# (0.119 / 0.115, rigid 0.09 / 0.09, NME 130 %), start 4 found the face (0.049 / 0.04; 1.5 mm
# median error), now returned. On the quick widened set (45 pairs) 1 of 43 plausible runs came this
# close (no other start was plausible there: same result), so the extra starts cost almost nothing.
MARGINAL_SHAPE_DISTANCE = 0.11
MARGINAL_RIGID_SHAPE_DISTANCE = 0.085


def _marginal(verdict) -> bool:
    return (verdict.shape_distance > MARGINAL_SHAPE_DISTANCE
            or verdict.measures.get("rigid_shape_distance", 0.0) > MARGINAL_RIGID_SHAPE_DISTANCE)


def _least_distorted(runs: list[MatchResult]) -> MatchResult:
    """The plausible run whose found configuration is closest to the model's (both distances)."""
    return min(runs, key=lambda r: r.plausibility.shape_distance
               + r.plausibility.measures.get("rigid_shape_distance", 0.0))


def _match_once(model_mesh: FaceMesh, model_landmarks: Landmarks, input_mesh: FaceMesh, *,
                    pinned: Landmarks | None = None, edges=None, lam: float = 0.5, lam_a: float = 0.5,
                    lam_s: float = 0.5, c_a: str | float = "auto", c_s: str | float = "edge",
                    gate_radius_mm: float = 4.0, order: str = "best-first",
                    propagate: str = "shepard", propagate_sigma_mm: float = 25.0,
                    refine_radius_mm: float = 5.0, curvature_radius_mm: float = 10.0,
                    use_color: bool = True, color_space: str = "rgb", color_normalize: bool = True,
                    appearance: str = "patch", patch_radius_mm: float = 5.0, patch_mm_per_pixel: float = 0.5,
                    candidate_options: dict | None = None, alignment: Alignment | None = None,
                    deform: bool = True, deform_options: dict | None = None,
                    prior_weight: float = 0.3, prior_mm: float = 2.0,
                    shape_prior_weight: float | None = 2.0,
                    give_up_shape_distance: float | None = None, lip_corners: bool = True,
                    contour_stage: int | None = 1, keep_prior_point: bool = True,
                    rng: np.random.Generator | int | None = 0) -> MatchResult:
    """One matching run (no plausibility check): see :func:`match_landmarks` and the module docstring.

    Parameters
    ----------
    model_mesh : FaceMesh
        The landmarked model, mm.
    model_landmarks : Landmarks
        Landmarks on `model_mesh` (any scheme; iBUG-68 subsets use the shipped graph).
    input_mesh : FaceMesh
        The scan to landmark, mm, any pose and position.
    pinned : Landmarks, optional
        Landmarks already known on the input (names from the model's); those flagged pinned (or
        all, when none is flagged) are kept exactly and the rest are matched around them.
    edges : (e, 2) int or sequence of name pairs, optional
        Model graph G_m (default: :func:`facereg.landmarks.graph.graph_edges`).
    lam, lam_a, lam_s : float in [0, 1]
        Weights of eqs. 1, 2 and 4 (the paper's 0.5 each; alternatives measured in the module
        docstring).
    c_a : "auto" or float
        Appearance normalisation C_A (see the module docstring).
    c_s : "edge" or float
        Edge-length normalisation C_S: relative to the model edge, or in mm.
    gate_radius_mm : float
        Candidates farther than this from a landmark's current G_d position are not considered.
    order : {"confident-first", "best-first", "fixed"}
        Which pair the greedy step assigns next.
    propagate : {"shepard", "none"}
        How unassigned points of G_d follow the assigned ones.
    propagate_sigma_mm : float
        Width of the Shepard weights.
    refine_radius_mm : float
        Radius of the final per-landmark search over input vertices (0 = off).
    curvature_radius_mm : float
        Ball radius of the quadric-fit curvature behind mu_HK.
    use_color : bool
        Use mu_UV when both meshes have real colour.
    color_space : {"rgb", "lab"}
        Space of mu_UV.
    color_normalize : bool
        z-score colours per face before comparing.
    appearance : {"patch", "point"}
        How d_UV compares colour: ``"point"`` the colour at the two points (the paper's mu_UV);
        ``"patch"`` the texture around them (:mod:`facereg.landmarks.patches`: NCC of a square of
        side 2 x `patch_radius_mm` in a frontal view of `patch_mm_per_pixel`, the model deformed
        onto the input). Only with colour on both meshes.
    candidate_options : dict, optional
        Keyword arguments for :func:`facereg.landmarks.candidates.detect_candidates`.
    alignment : Alignment, optional
        A precomputed pre-alignment (skips :func:`align_model`).
    deform : bool
        Run the non-rigid pre-alignment (:func:`facereg.landmarks.align.deform_model`) after the
        similarity; off, G_m is the similarity-aligned model (the paper's literal pipeline).
    deform_options : dict, optional
        Keyword arguments for :func:`facereg.landmarks.align.deform_model`.
    prior_weight, prior_mm : float
        Weight of the term ``prior_weight * |x - P0_m| / prior_mm`` added to E: the distance of a
        point from the landmark's deformed model position (0 = the paper's E alone).
    shape_prior_weight : float or None
        The prior's weight for the inner landmarks (not jaw, not brows) when the pair has no
        colour (d_A = d_HK alone, which is shared by a whole crease or ridge) and P0 comes from the
        deformation (``deform=True``); None = `prior_weight` everywhere.
        Measured in the module docstring ("Geometry-only pairs").
    give_up_shape_distance : float, optional
        Stop (raise ``_Implausible``) right after the deformation when the deformed landmarks'
        Procrustes distance to the model's (visible brows, nose and eyes, see
        :func:`facereg.landmarks.plausibility.configuration_distances`) exceeds this: the run
        would be refused anyway, and the attributes, candidates and matching are ~2/3 of its cost.
    lip_corners : bool
        After the matching, move the mouth corners (iBUG 48, 54) outward to the ends of the
        input's lip colour when the input has real colour (and `use_color`):
        :func:`facereg.landmarks.mouth.lip_colour_corners`, measured in the module docstring
        ("Mouth corners from the lip colour").
    contour_stage : int or None
        The jaw contour landmarks (``jaw_*``) are carried by the deformation field as it was at
        the end of this stiffness stage (:attr:`facereg.landmarks.align.Deformation.stage_translations`:
        0 = the similarity and jaw opening alone, 1 = after the first, stiffest stage); None = the
        final field, as for the other landmarks. Measured in the module docstring ("Jaw contour
        from the stiff field").
    keep_prior_point : bool
        On a pair with colour on both sides, each landmark's deformed-model point P0 (on the input
        surface) is one more point of its refinement, besides the input vertices. Measured in the
        module docstring ("Refinement: the deformed model's own point").
    rng : Generator, int or None
        Seeds the candidate grid.

    Returns
    -------
    MatchResult
        ``landmarks`` has the model's scheme and names, positions on the input surface (mm), the
        nearest input vertex, ``pinned`` flags and extras ``cost``, ``d_a``, ``d_s``,
        ``confidence`` (k,).
    """
    from facereg.landmarks.candidates import detect_candidates

    for name, value in (("lam", lam), ("lam_a", lam_a), ("lam_s", lam_s)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {value}")
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    if appearance not in APPEARANCES:
        raise ValueError(f"appearance must be one of {APPEARANCES}, got {appearance!r}")
    if propagate not in PROPAGATIONS:
        raise ValueError(f"propagate must be one of {PROPAGATIONS}, got {propagate!r}")
    names = tuple(model_landmarks.names)
    k = len(names)
    if k < 3:
        raise LandmarkFitError(f"the model has {k} landmarks; at least 3 are needed")
    edges = graph_edges(names, edges=edges)
    neighbors = neighbor_lists(edges, k)
    pinned_index, pinned_positions = _pinned_index(pinned, names)

    # 1. Pre-alignment. Model landmarks off the model's surface (e.g. unseen by a scanner) keep
    # their own position and are matched by structure alone.
    model_positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    model_closest = model_mesh.closest_points(model_positions)
    on_model = model_closest.distance_mm <= _ON_SURFACE_MM
    model_points = np.where(on_model[:, None], model_closest.points, model_positions)
    if alignment is None:
        pairs = (model_points[pinned_index], pinned_positions) if len(pinned_index) >= 3 else None
        alignment = align_model(model_mesh, model_landmarks, input_mesh, pinned_pairs=pairs)
    # Work in the model's orientation: the input is turned by the inverse of the alignment's rigid
    # part (its mm scale kept), so the axis-aligned cells of the samplers see the same face
    # whatever the input's pose (exact invariance to a rigid motion).
    scale = alignment.scale
    rigid = alignment.matrix.copy()
    rigid[:3, :3] /= scale
    to_canonical = np.linalg.inv(rigid)
    input_mesh = _moved_rigidly(input_mesh, to_canonical)
    given_pinned = pinned_positions
    pinned_positions = geometry.transform_points(pinned_positions, to_canonical)
    local_alignment = alignment._replace(matrix=to_canonical @ alignment.matrix)
    aligned = geometry.transform_points(model_points, local_alignment.matrix)

    # 2. Non-rigid pre-alignment: the model's face deformed onto the input carries the landmarks.
    if deform:
        anchors = (aligned[pinned_index], pinned_positions) if len(pinned_index) else None
        field = deform_model(model_mesh, model_landmarks, input_mesh, local_alignment, anchors=anchors,
                             **(deform_options or {}))
        sides = landmark_sides(names, aligned, field.seam)
        p0 = field.displace(aligned, sides=sides)
        if contour_stage is not None:   # the face's outline: see "Jaw contour from the stiff field"
            contour = np.array([n.startswith(_CONTOUR_PREFIXES) for n in names], dtype=bool)
            if contour.any():
                stage = min(contour_stage, len(field.stage_translations) - 1)
                p0[contour] = field.displace(aligned[contour], sides=None if sides is None else sides[contour],
                                             stage=stage)
    else:
        field = sides = None
        p0 = aligned.copy()
    deformed_model_landmarks = p0.copy()
    p0[pinned_index] = pinned_positions

    # 3. Attributes on crops of both meshes (curvature only near the landmarks).
    margin = gate_radius_mm + refine_radius_mm + curvature_radius_mm + 2.0
    # Only vertices in the landmarks' bounding box + margin can be within the margin of one.
    box = np.flatnonzero(in_box(input_mesh.vertices, p0.min(axis=0) - margin, p0.max(axis=0) + margin))
    input_near = np.full(input_mesh.vertex_count, np.inf)
    input_near[box] = cKDTree(p0).query(input_mesh.vertices[box], distance_upper_bound=margin,
                                        workers=geometry.query_workers(len(box)))[0]
    if np.isfinite(input_near).sum() < 30:
        raise LandmarkFitError("the model did not align onto the input (no input surface near the "
                               "aligned landmarks): is the input a face scan in mm?",
                               path=input_mesh.name or None)
    crop, crop_to_input = crop_mesh(input_mesh, np.isfinite(input_near))
    if crop.face_count < 10:   # vertices near the landmarks but (almost) no triangles among them
        raise LandmarkFitError("the model did not align onto the input (no input surface near the "
                               "aligned landmarks): is the input a face scan in mm?",
                               path=input_mesh.name or None)
    # On the input surface (the crop holds every point within `margin` of the deformed landmarks).
    projected = closest_points_near(crop, p0)
    # Visible: scan surface under the deformed landmark, not only a hole's border beside it, and
    # facing the way the deformed model's surface faces there (not another side of the head).
    on_border = _on_border(input_mesh.faces, crop_to_input[crop.kdtree.query(p0)[1]])
    facing = _normal_agreement(model_mesh, model_closest, crop, projected, alignment=local_alignment,
                               field=field, sides=sides)
    visible = ((projected.distance_mm <= _PROJECT_MM) & ~(on_border & (projected.distance_mm > _BORDER_MM))
               & ((facing >= np.cos(np.radians(_NORMAL_AGREE_DEG))) | ~on_model
                  | np.array([n.startswith(_NORMAL_FREE_PREFIXES) for n in names], dtype=bool)))
    visible[pinned_index] = True
    p0 = np.where((projected.distance_mm <= _PROJECT_MM)[:, None], projected.points, p0)
    p0[pinned_index] = pinned_positions
    if give_up_shape_distance is not None:   # a start that bent the model out of shape: stop here
        from facereg.landmarks.plausibility import configuration_distances

        _, distance = configuration_distances(names, p0, model_positions, visible)
        if distance > give_up_shape_distance:
            raise _Implausible(f"eyes, nose and brows {distance:.2f} from the model's (Procrustes)")
    both_color = use_color and model_mesh.has_real_color and input_mesh.has_real_color
    from facereg.landmarks.memo import points_key

    model_anchors = model_points[on_model] if on_model.any() else model_points
    model_crop, model_crop_index, model_distance, model_hk_crop = _model_crop(
        model_mesh, model_anchors, margin=margin, curvature_radius_mm=curvature_radius_mm)
    model_attr = _Attributes(_model_colors(model_mesh, model_crop, model_distance,
                                           f"{margin!r}:{curvature_radius_mm!r}:{points_key(model_anchors)}",
                                           color_space=color_space, color_normalize=color_normalize)
                             if both_color else None,
                             model_hk_crop, None)
    # At the landmarks: their model triangle's corners in the crop (off-surface ones: any vertex).
    to_crop = np.full(model_mesh.vertex_count, -1, dtype=np.int64)
    to_crop[model_crop_index] = np.arange(len(model_crop_index))
    corners = to_crop[model_mesh.faces[model_closest.face_index]]
    corners = np.where(corners >= 0, corners, 0)
    model_color = (None if model_attr.color is None
                   else np.einsum("kj,kjd->kd", model_closest.barycentric, model_attr.color[corners]))
    model_hk = np.einsum("kj,kjd->kd", model_closest.barycentric, model_attr.hk[corners])

    region_distance = cKDTree(p0).query(crop.vertices, workers=geometry.query_workers(crop.vertex_count))[0]
    input_attr = _attributes(crop, curvature_radius_mm=curvature_radius_mm, use_color=both_color,
                             color_space=color_space, normalize_mask=region_distance <= 15.0,
                             color_normalize=color_normalize,
                             where=region_distance <= gate_radius_mm + refine_radius_mm + 1.0)

    # 4. Candidates on the input's face region near the deformed landmarks (a sub-crop: the
    # detectors' cost follows its size).
    gate_crop, gate_to_crop = crop_mesh(crop, region_distance <= gate_radius_mm + 2.0)
    sub = input_attr.curvatures
    options = {"vertex_mask": region_distance[gate_to_crop] <= gate_radius_mm + 1.0, "rng": rng,
               "curvatures": sub._make(getattr(sub, f)[gate_to_crop] for f in sub._fields),
               "curvature_radius_mm": curvature_radius_mm}
    options.update(candidate_options or {})
    candidates = detect_candidates(gate_crop, **options)
    cand_points = candidates.points
    cand_faces = gate_to_crop[gate_crop.faces[candidates.face_index]]     # crop vertex per corner
    cand_color = (None if input_attr.color is None
                  else np.einsum("kj,kjd->kd", candidates.barycentric, input_attr.color[cand_faces]))
    cand_hk = np.einsum("kj,kjd->kd", candidates.barycentric, input_attr.hk[cand_faces])

    patches = None
    if appearance == "patch" and model_attr.color is not None and input_attr.color is not None:
        patches = _texture_patches(model_crop, model_attr.color, input_crop=crop, input_color=input_attr.color,
                                   alignment=local_alignment, field=field, centres=deformed_model_landmarks,
                                   names=names, patch_radius_mm=patch_radius_mm,
                                   search_radius_mm=gate_radius_mm + refine_radius_mm + 2.0,
                                   mm_per_pixel=patch_mm_per_pixel)
    if c_a == "auto":
        if patches is not None:   # (1 - NCC) / 2 is 0.5 for unrelated texture: d_UV = 1 there
            c_uv = 0.5
        else:
            c_uv = (float(np.median(np.linalg.norm(model_color[:, None] - cand_color[None], axis=2)))
                    if model_color is not None and cand_color is not None and len(cand_points) else 1.0)
        c_hk = float(np.median(np.linalg.norm(model_hk[:, None] - cand_hk[None], axis=2))) if len(cand_points) else 1.0
        c_uv, c_hk = max(c_uv, 1e-6), max(c_hk, 1e-6)
    else:
        c_uv = c_hk = float(c_a)
    costs = _Costs(model_positions=p0, neighbors=neighbors, model_color=model_color, model_hk=model_hk,
                   lam=np.where(on_model, lam, 0.0), lam_a=lam_a, lam_s=lam_s, c_uv=c_uv, c_hk=c_hk, c_s=c_s,
                   prior_weight=_prior_weights(names, prior_weight, None if both_color or not deform else shape_prior_weight),
                   prior_mm=prior_mm, patches=patches)

    # 4. Greedy assignment.
    positions = p0.copy()
    assigned = np.zeros(k, dtype=bool)
    positions[pinned_index] = pinned_positions
    assigned[pinned_index] = True
    deformed = _propagate(p0, assigned, positions, mode=propagate, sigma_mm=propagate_sigma_mm)
    cost = np.zeros(k)
    d_a_out, d_s_out = np.zeros(k), np.zeros(k)
    confidence = np.ones(k)
    used = np.zeros(len(cand_points), dtype=bool)
    tree = cKDTree(cand_points) if len(cand_points) else None
    assignment_order = list(pinned_index)
    for _ in range(k - int(assigned.sum())):
        free = np.flatnonzero(~assigned)
        groups = tree.query_ball_point(deformed[free], gate_radius_mm) if tree is not None else [[] for _ in free]
        best = _best_per_landmark(costs, free, groups, used, cand_points, cand_color, cand_hk, deformed)
        if order == "best-first":
            pick = int(np.argmin(best["cost"]))
        elif order == "confident-first":
            pick = int(np.argmax(best["margin"]))
        else:
            pick = 0
        m = int(free[pick])
        if best["index"][pick] >= 0:
            c = int(best["index"][pick])
            positions[m] = cand_points[c]
            used[c] = True
        else:   # empty gate: the closest surface point to the G_d position
            positions[m] = closest_points_near(crop, deformed[m][None]).points[0]
        cost[m], d_a_out[m], d_s_out[m] = best["cost"][pick], best["d_a"][pick], best["d_s"][pick]
        confidence[m] = best["confidence"][pick]
        assigned[m] = True
        assignment_order.append(m)
        deformed = _propagate(p0, assigned, positions, mode=propagate, sigma_mm=propagate_sigma_mm)
    greedy_positions = positions.copy()

    # 5. Local refinement over input vertices (and, on a pair with colour on both sides, the
    # landmark's own deformed-model point P0 on the input surface: see "Refinement" above).
    if refine_radius_mm > 0:
        vertex_tree = crop.kdtree
        movable = np.setdiff1d(np.arange(k), pinned_index)
        own = both_color & (projected.distance_mm <= _PROJECT_MM) if keep_prior_point else np.zeros(k, dtype=bool)
        own_corners = crop.faces[projected.face_index]
        own_hk = np.einsum("kj,kjd->kd", projected.barycentric, input_attr.hk[own_corners])
        own_color = (None if input_attr.color is None
                     else np.einsum("kj,kjd->kd", projected.barycentric, input_attr.color[own_corners]))
        for _sweep in range(2):
            for m in movable:
                near = np.asarray(vertex_tree.query_ball_point(positions[m], refine_radius_mm), dtype=np.int64)
                if len(near) == 0:
                    continue
                points = crop.vertices[near]
                color = None if input_attr.color is None else input_attr.color[near]
                hk = input_attr.hk[near]
                if own[m] and np.linalg.norm(p0[m] - positions[m]) <= refine_radius_mm:
                    points = np.vstack([points, p0[m]])
                    hk = np.vstack([hk, own_hk[m]])
                    color = None if color is None else np.vstack([color, own_color[m]])
                total, d_a, d_s = costs.total(np.full(len(points), m), points, color, hk, positions)
                j = int(np.argmin(total))
                if total[j] < cost[m] or _sweep == 0:
                    positions[m] = points[j]
                    cost[m], d_a_out[m], d_s_out[m] = total[j], d_a[j], d_s[j]

    lip_moved = np.zeros(k, dtype=bool)
    # 6. Mouth corners at the ends of the input's lip colour (an expression's mouth, not the model's).
    if lip_corners and use_color and input_mesh.has_real_color:
        from facereg.attributes import vertex_colors
        from facereg.landmarks.memo import memoised
        from facereg.landmarks.mouth import lip_colour_corners

        crop_rgb = memoised(crop, "vertex-colors:rgb", lambda: vertex_colors(crop))   # (as _colors made it)
        if crop_rgb is not None:
            # a corner with no surface under it (reset to the deformed model below) stays, and so
            # do its side's lip points: they would follow a move that is then undone
            stay = ~visible
            stay[pinned_index] = True
            moved = lip_colour_corners(crop.vertices, crop_rgb, positions, names, tree=crop.kdtree, fixed=stay)
            lip_moved = (moved != positions).any(axis=1)
            positions = moved
    positions[~visible] = deformed_model_landmarks[~visible]   # not snapped onto a border
    scoring = LandmarkScoring(costs, crop=crop, attributes=input_attr,
                              hk_known=region_distance <= gate_radius_mm + refine_radius_mm + 1.0,
                              curvature_radius_mm=curvature_radius_mm, to_canonical=to_canonical)
    vertex_index = crop_to_input[crop.kdtree.query(positions)[1]]
    if len(pinned_index):
        vertex_index[pinned_index] = input_mesh.kdtree.query(positions[pinned_index])[1]
    positions = geometry.transform_points(positions, rigid)
    if lip_moved.any():   # their costs, and their neighbours' (structure), where they are now
        rescore = lip_moved.copy()
        for m in np.flatnonzero(lip_moved):
            rescore[list(neighbors[m])] = True
        rescore[pinned_index] = False
        total, d_a, d_s = scoring.terms(positions)
        cost[rescore], d_a_out[rescore], d_s_out[rescore] = total[rescore], d_a[rescore], d_s[rescore]
    greedy_positions = geometry.transform_points(greedy_positions, rigid)
    p0 = geometry.transform_points(p0, rigid)
    cand_points = geometry.transform_points(cand_points, rigid)
    positions[pinned_index] = given_pinned              # exactly as given
    cost[pinned_index] = d_a_out[pinned_index] = d_s_out[pinned_index] = 0.0
    pinned_flags = np.zeros(k, dtype=bool)
    pinned_flags[pinned_index] = True
    landmarks = Landmarks(model_landmarks.scheme, names, positions, vertex_index, pinned_flags,
                          {"cost": cost, "d_a": d_a_out, "d_s": d_s_out, "confidence": confidence,
                           "visible": visible})
    return MatchResult(landmarks, alignment, p0, greedy_positions, cand_points, edges,
                       np.array(assignment_order, dtype=np.int64), scoring=scoring)


class LandmarkScoring:
    """A run's cost E (eq. 1 with its prior) for landmark positions given on the input: the same
    terms, weights, normalisations, deformed model positions P0 and pins as the run's matching.

    Appearance is read at the closest point of the run's input crop (curvature computed on demand
    where the run did not need it); the structure term compares the edges to the neighbours'
    positions in a given configuration. Built by :func:`_match_once`; use :func:`score_landmarks`.
    """

    def __init__(self, costs: _Costs, *, crop: FaceMesh, attributes: _Attributes, hk_known: NDArray,
                 curvature_radius_mm: float, to_canonical: NDArray):
        self._costs, self._crop, self._to_canonical = costs, crop, to_canonical
        self._color = attributes.color
        self._hk, self._hk_known = attributes.hk.copy(), np.asarray(hk_known, dtype=bool).copy()
        self._curvature_radius_mm = curvature_radius_mm

    def _hk_at(self, corners: NDArray) -> NDArray:
        missing = np.unique(corners[~self._hk_known[corners]])
        if len(missing):   # points the run never looked at: the same quadric fit, cached
            from facereg.attributes import hk_attribute, principal_curvatures

            mask = np.zeros(len(self._hk), dtype=bool)
            mask[missing] = True
            curvatures = principal_curvatures(self._crop.vertices, self._crop.faces,
                                              radius_mm=self._curvature_radius_mm, vertex_mask=mask)
            self._hk[missing] = hk_attribute(curvatures.H, curvatures.K)[missing]
            self._hk_known[missing] = True
        return self._hk[corners]

    def __call__(self, positions: ArrayLike, context: ArrayLike | None = None) -> NDArray[np.float64]:
        return self.terms(positions, context)[0]

    def terms(self, positions: ArrayLike, context: ArrayLike | None = None
              ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(k,) E, d_A and d_S of each landmark at `positions` (k, 3) mm on the input, neighbours
        at `context` (default `positions`)."""
        points = geometry.transform_points(np.asarray(positions, dtype=np.float64).reshape(-1, 3),
                                           self._to_canonical)
        k = len(self._costs.p0)
        if len(points) != k:
            raise ValueError(f"positions must be ({k}, 3), got {len(points)} points")
        around = (points if context is None else
                  geometry.transform_points(np.asarray(context, dtype=np.float64).reshape(k, 3), self._to_canonical))
        closest = self._crop.closest_points(points)
        corners = self._crop.faces[closest.face_index]
        hk = np.einsum("kj,kjd->kd", closest.barycentric, self._hk_at(corners))
        color = (None if self._color is None
                 else np.einsum("kj,kjd->kd", closest.barycentric, self._color[corners]))
        return self._costs.total(np.arange(k), points, color, hk, around)


def score_landmarks(result: MatchResult, positions: ArrayLike, *, context: ArrayLike | None = None
                    ) -> NDArray[np.float64]:
    """(k,) cost E of each landmark at `positions` (k, 3) mm on the input, under `result`'s run.

    Landmark m is scored at ``positions[m]`` with its graph neighbours at ``context`` (k, 3)
    (default: `positions` themselves), by the terms of the run that made `result` (appearance,
    structure against its deformed model, prior, its pins in P0): lower is better, and scores of
    two positions of one landmark under the same context are comparable.
    """
    if result.scoring is None:
        raise ValueError("this MatchResult carries no scoring (made by an older matcher)")
    return result.scoring(positions, context)


class Rerun(NamedTuple):
    positions: NDArray[np.float64]   # (k, 3) the merged positions, mm
    moved: NDArray[np.bool_]         # (k,) took the new run's position
    cost: NDArray[np.float64]        # (k,) score at the new run's position, merged context
    previous_cost: NDArray[np.float64]   # (k,) score at the previous position, same context


def keep_better(result: MatchResult, previous: ArrayLike, *, movable: ArrayLike) -> Rerun:
    """Merge a re-run into earlier positions: a `movable` landmark takes `result`'s position only
    where that scores lower than its `previous` (k, 3) position under `result`'s own cost
    (:func:`score_landmarks`), with every neighbour where the merge puts it; the others keep
    `previous` exactly.

    The costs of the earlier run cannot be compared (other pins, another deformed model). Starting
    from every movable landmark moved, those not better are put back until none is left: each
    landmark that moves is then cheaper where it moved than where it was, in the final
    configuration (a put-back one may change its neighbours' verdict, so this repeats, at most k
    times, each a vectorised scoring).
    """
    new = np.asarray(result.landmarks.positions, dtype=np.float64)
    previous = np.asarray(previous, dtype=np.float64).reshape(new.shape)
    take = np.asarray(movable, dtype=bool) & (new != previous).any(axis=1)
    while True:
        merged = np.where(take[:, None], new, previous)
        cost = score_landmarks(result, new, context=merged)
        previous_cost = score_landmarks(result, previous, context=merged)
        worse = take & ~(cost < previous_cost)
        if not worse.any():
            return Rerun(merged, take, cost, previous_cost)
        take &= ~worse


def _ball_normals(mesh: FaceMesh, centres: NDArray, radius_mm: float) -> NDArray[np.float64]:
    """(k, 3) mean vertex normal of `mesh` over the vertices within `radius_mm` of each centre
    (the closest vertex's when none is): a normal at the scale of a few mm, which an eyelid's or a
    lip's fold does not turn round."""
    groups = mesh.kdtree.query_ball_point(centres, radius_mm)
    nearest = mesh.kdtree.query(centres)[1]
    groups = [g if len(g) else [n] for g, n in zip(groups, nearest)]
    flat = np.concatenate([np.asarray(g, dtype=np.int64) for g in groups])
    starts = np.cumsum([0] + [len(g) for g in groups[:-1]])
    return geometry.normalize_rows(np.add.reduceat(mesh.vertex_normals[flat], starts, axis=0))


def _normal_agreement(model_mesh: FaceMesh, model_closest, crop: FaceMesh, projected, *, alignment: Alignment,
                      field, sides, radius_mm: float = _NORMAL_RADIUS_MM) -> NDArray[np.float64]:
    """(k,) cosine between the input's normal where each landmark was put on it (`projected`,
    closest points on `crop`) and the model's normal at the landmark, moved like the landmark
    (similarity `alignment` then the deformation `field`, if any).

    Both normals are means over a ball of `radius_mm` (:func:`_ball_normals`); the model's is
    turned by the field as two chords of +-`radius_mm` across it are (an expression bends the
    surface). If most landmarks disagree by more than 90 degrees the input's triangles are wound
    the other way: its normals are turned round.
    """
    from facereg.landmarks.memo import memoised, points_key

    normal = memoised(model_mesh, f"ball-normals:{radius_mm!r}:{points_key(model_closest.points)}",
                      lambda: _ball_normals(model_mesh, model_closest.points, radius_mm))
    helper = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = geometry.normalize_rows(np.cross(normal, helper))
    t2 = np.cross(normal, t1)
    centre = model_closest.points
    stencil = np.stack([centre + radius_mm * t1, centre - radius_mm * t1,
                        centre + radius_mm * t2, centre - radius_mm * t2], axis=1)   # (k, 4, 3)
    moved = geometry.transform_points(stencil.reshape(-1, 3), alignment.matrix)
    if field is not None:
        moved = field.displace(moved, sides=None if sides is None else np.repeat(sides, 4))
    moved = moved.reshape(-1, 4, 3)
    model_normal = geometry.normalize_rows(np.cross(moved[:, 0] - moved[:, 1], moved[:, 2] - moved[:, 3]))
    if np.linalg.det(alignment.matrix[:3, :3]) < 0:   # a reflection turns the cross product round
        model_normal = -model_normal
    input_normal = _ball_normals(crop, projected.points, radius_mm)
    cosine = np.einsum("kd,kd->k", model_normal, input_normal)
    near = projected.distance_mm <= _PROJECT_MM
    if near.sum() >= 3 and np.median(cosine[near]) < 0.0:
        cosine = -cosine
    return cosine


def _on_border(faces: NDArray, vertices: NDArray) -> NDArray[np.bool_]:
    """(p,) True where vertex `vertices[i]` lies on a border edge of the triangles `faces` (m, 3).

    Only the triangles around the given vertices are looked at: an edge at a vertex is in one of
    its triangles, so its count there is its count in the whole mesh."""
    mark = np.zeros(int(faces.max(initial=-1)) + 1 if faces.size else 0, dtype=bool)
    vertices = np.asarray(vertices, dtype=np.int64)
    mark[vertices[vertices < len(mark)]] = True
    around = faces[geometry.corner_any(mark, faces)]   # = np.isin(faces, vertices), without its sort
    edges = np.sort(np.concatenate([around[:, [0, 1]], around[:, [1, 2]], around[:, [2, 0]]]), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    border = np.unique(unique[count == 1])
    return np.isin(vertices, border)


def _texture_patches(model_crop: FaceMesh, model_color: NDArray, *, input_crop: FaceMesh, input_color: NDArray,
                     alignment: Alignment, field, centres: NDArray, names, patch_radius_mm: float,
                     search_radius_mm: float, mm_per_pixel: float):
    """NCC maps of the model's texture around each deformed landmark over the input's texture."""
    from facereg.landmarks.align import face_frame
    from facereg.landmarks.patches import frontal_view, patch_maps, render_view

    model_vertices = geometry.transform_points(model_crop.vertices, alignment.matrix)
    if field is not None:
        model_vertices = field.displace(model_vertices)
    rotation = face_frame(names, centres, model_vertices, model_crop.faces)
    view = frontal_view(centres, rotation, mm_per_pixel=mm_per_pixel,
                        margin_mm=search_radius_mm + patch_radius_mm + 2.0)
    model_image, model_seen = render_view(view, model_vertices, model_crop.faces, model_color)
    input_image, input_seen = render_view(view, input_crop.vertices, input_crop.faces, input_color)
    return patch_maps(view, model_image, model_seen, input_image, input_seen, centres,
                      patch_radius_mm=patch_radius_mm, search_radius_mm=search_radius_mm)


def _best_per_landmark(costs: _Costs, free: NDArray, groups, used: NDArray, points: NDArray,
                       color: NDArray | None, hk: NDArray, deformed: NDArray) -> dict:
    """Best candidate, its cost terms, margin and confidence for each free landmark."""
    count = len(free)
    landmark_of, cand = [], []
    for i, group in enumerate(groups):
        group = np.asarray(group, dtype=np.int64)
        group = group[~used[group]] if len(group) else group
        landmark_of.append(np.full(len(group), i, dtype=np.int64))
        cand.append(group)
    landmark_of = np.concatenate(landmark_of) if count else np.zeros(0, np.int64)
    cand = np.concatenate(cand) if count else np.zeros(0, np.int64)
    out = {"index": np.full(count, -1), "cost": np.full(count, np.inf), "d_a": np.zeros(count),
           "d_s": np.zeros(count), "margin": np.full(count, -np.inf), "confidence": np.zeros(count)}
    if len(cand) == 0:
        return _fill_empty(costs, free, out, deformed)
    total, d_a, d_s = costs.total(free[landmark_of], points[cand], None if color is None else color[cand],
                                  hk[cand], deformed)
    order = np.lexsort((total, landmark_of))
    landmark_sorted = landmark_of[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = landmark_sorted[1:] != landmark_sorted[:-1]
    best_rows = order[first]
    who = landmark_of[best_rows]
    out["index"][who] = cand[best_rows]
    out["cost"][who], out["d_a"][who], out["d_s"][who] = total[best_rows], d_a[best_rows], d_s[best_rows]
    # The best alternative more than 5 mm from each landmark's best point.
    best_point = np.zeros((count, 3))
    best_point[who] = points[cand[best_rows]]
    far = np.linalg.norm(points[cand] - best_point[landmark_of], axis=1) > _ALT_DISTANCE_MM
    alt = np.full(count, np.inf)
    np.minimum.at(alt, landmark_of[far], total[far])
    best_cost = out["cost"]
    found = np.isfinite(best_cost)
    alt = np.where(np.isfinite(alt), alt, np.where(found, best_cost, 0.0) + 1.0)
    out["margin"][found] = alt[found] - best_cost[found]
    out["confidence"][found] = np.clip(1.0 - best_cost[found] / np.maximum(alt[found], 1e-12), 0.0, 1.0)
    missing = out["index"] < 0
    if missing.any() and missing.all():
        return _fill_empty(costs, free, out, deformed)
    return out


def _fill_empty(costs: _Costs, free: NDArray, out: dict, deformed: NDArray) -> dict:
    """All gates empty: every landmark would take its G_d point; structure cost decides order."""
    d_s = costs.structure(free, deformed[free], deformed)
    out["cost"] = (1.0 - costs.lam[free]) * d_s + costs.lam[free]
    out["d_a"], out["d_s"] = np.ones(len(free)), d_s
    out["margin"] = -out["cost"]
    return out
