"""Clean a segmentation mask against its depth before the model sees the masked points.

A segmenter's mask is a hint, not the truth: a grown mask brings in the table, a wall or a
neighbour, and any mask brings in flying pixels and specks. ``clean_mask`` drops, in order:

1. ``plane``: points on the dominant plane of a ring of pixels just outside the mask (the support
   surface or wall the object stands against), found by RANSAC, whose local surface normal is
   the plane's too, in patches that go on beyond the mask: the object's sides where it meets the
   table are near the plane but face elsewhere, and a mug's floor is walled in, so both stay.
   A normal is taken on the pixel's own side of a depth edge, so the table right beside the
   object's outline is the table's. Skipped when the ring has no dominant plane (at least
   ``plane_min_inliers`` of it).
2. ``flying``: pixels within ``flying_px`` of a depth edge, where a sensor mixes the depths of
   the surfaces either side, and lone outliers, join the surfaces of rule 3 only where they are
   smooth with one; the rest are dropped. A chain of such mixed depths would otherwise join an
   object to the background behind it somewhere along its outline, and then no later rule could
   tell the two apart. ``flying_px = 0`` turns the rule off.
3. ``discontinuity``: the mask's pixels are split into surfaces, 4-neighbours joined where their
   depths differ by at most ``jump_m + jump_per_m2 z²``. The largest surface is the main one. A
   surface apart from it with background between the two is dropped: most pixels on the image
   line between them lie on the support plane or behind both, where an object cut in two by an
   occluder shows the occluder in front.
   A surface that touches the main one across a depth edge, or comes within ``attached_m`` of it
   in space, is attached and stays, here and in the ``small`` rule: a mug's handle, seen over the
   table through its hole. (Dropping every surface behind the main one across an edge removed under 1%
   more of a grown mask's background on real frames and, on a mug seen from above, half of it.)
4. ``rim``: surfaces that touch the main one across a depth edge, lie behind it where they touch
   and, by their median depth, more than ``rim_gap`` × the object's diameter behind its median,
   go on without a depth edge into what is known not to be the object (off the mask, or the
   support plane), and are thin (no pixel deeper inside the mask than ``rim_ratio`` of the main
   surface's own depth inside it): the background a grown mask sees just past the object's
   silhouette. A handle peeking out behind a mug's body stays, since the scene beyond it lies
   deeper still; so do a thick surface behind a rim and a sliver of a cup's inside seen past its
   rim, walled in by the cup. On every third target of the project's own test split, masks true
   and grown by 4 px, the object's own surfaces that the other tests let through lay 0.28-0.51
   diameters behind, and background from 0.01 (5% of it within 0.35): the gap test keeps all but
   68 of those 1,029 object pixels and drops 79% of that background.
5. ``small``: surfaces with fewer than ``min_component_fraction`` of the valid pixels (or fewer
   than ``min_component_points``) that are not attached: specks, flying pixels.
6. ``diameter``: points farther than ``diameter_margin`` × the object's diameter from the main
   surface's median point; no two points of the object are farther apart than its diameter.

What it cannot remove: background that continues the object's surface without a depth edge, off
the dominant plane. The model is trained on corrupted masks for that (``model.data.masks``).

The package: the settings and result (``config``), the rules applied in order (``mask``), the
window helpers (``windows``) and point maps (``geometry``) they share, the support plane
(``plane``), the surfaces (``surfaces``) and the rules over them (``rules``).
"""
from model.inference.clean.config import RULES, CleanConfig, CleanResult, EmptyAfterCleaning
from model.inference.clean.mask import clean_mask, observed_cloud

__all__ = ["RULES", "CleanConfig", "CleanResult", "EmptyAfterCleaning", "clean_mask", "observed_cloud"]
