# Pipeline parameters shared by instance_registrar and matcher (generated from PipelineConfig
# by scripts/gen_pipeline_yaml.py). Give this file to both nodes: online and offline then give
# the same answer.
/**:
  ros__parameters:
    pipeline:
      # Name in the segmenter registry (``classical``, ``surface``, ``onnx``).
      segmenter: surface
      # Keyword options for the segmenter (e.g. ``model`` for onnx).
      segmenter_options: '{}'
      # Name in the matcher registry (``coherent``, ``paper``, ``paper-unweighted``, ``robust``).
      matcher: coherent
      # Fields of the configured matcher's own config, by name (dotted for nested ones), e.g.
      # ``{"temperature": 2.0, "facing.weight": 0}`` for ``coherent`` (a JSON object as a ROS
      # parameter, ``--matcher-option KEY=VALUE`` on the command line); see
      # :func:`rf_annotate_core.matching.configured_matcher`. They apply to ``matcher`` only, not
      # to another matcher asked for by name.
      matcher_options: '{}'
      # Instance registration (paper III-A).
      registration:
        # Depth beyond this is not back-projected into P_t (the paper: 1.5 m).
        depth_cutoff_m: 1.5
        # Voxel edge of the downsampling of instance and candidate clouds.
        voxel_size_m: 0.005
        # Cap on the points of one frame instance after downsampling.
        max_points_per_instance: 1500
        # Cap on the points of one candidate cloud in X-hat.
        max_track_points: 6000
        # Labelled regions with fewer pixels are not instances.
        min_instance_pixels: 40
        # Only every ``pixel_stride``-th pixel along rows and columns is back-projected (the voxel
        # grid is coarser than the pixels anyway) ...
        pixel_stride: 2
        # ... and at most this many rows: the stride grows with the image (4 at 480 rows), so the
        # cost per frame does not depend on the camera resolution; 0 = ``pixel_stride`` only.
        max_sample_rows: 120
        # A frame instance matches a candidate of X-hat when its Chamfer distances to it (both
        # directions, see the module docs) are below this.
        chamfer_threshold_m: 0.02
        # Share of the largest nearest-neighbour distances left out of each trimmed-mean Chamfer
        # distance, in [0, 1).
        chamfer_trim: 0.1
        # Query points drawn from a cloud to estimate a Chamfer distance.
        chamfer_samples: 250
        # A point this close to a cloud lies on it.
        inlier_distance_m: 0.01
        # A match also needs this share of the instance's points on the candidate (the rest may be
        # newly revealed surface) ...
        min_inlier_fraction: 0.5
        # ... at most this share on another candidate but not on this one (an instance joining two
        # known objects is no match for either) ...
        max_conflict_fraction: 0.15
        # ... and this share of the candidate's visible points on the instance.
        min_reverse_inlier_fraction: 0.6
        # An instance that matches no candidate is added to one as a part of it when this share of
        # its points lies on it (and few on others): of the candidates holding most of its points,
        # the one whose visible points it covers most (one that also holds a neighbour covers
        # less); also the share that makes a final candidate lie on another one.
        min_part_inlier_fraction: 0.85
        # Candidates of X-hat seen in less than this share of the frames in which they should have
        # been visible are pruned from X.
        min_visible_fraction: 0.5
        # Candidates seen in fewer frames are pruned from X.
        min_seen_frames: 3
        # A candidate should have been visible in a frame when at least this share of its points
        # project into the image, in front of the camera, within the depth cut-off and not behind
        # the observed depth.
        visible_point_fraction: 0.25
        # A candidate point more than this behind the observed depth at its pixel is hidden (by
        # another object or by its own near side).
        occlusion_margin_m: 0.03
        # Two final candidates whose Chamfer distance (or, for a candidate lying on another one's
        # surface, one-sided distance) is below this are one object.
        merge_threshold_m: 0.015
        # Two final candidates that share at least this share of the smaller one's points ...
        handover_overlap: 0.15
        # ... and were seen in the same frame in at most this share of the frames of the less seen
        # one are one object whose candidate was started again.
        handover_max_together: 0.25
        # A final candidate with at least this share of its points inside a larger one's convex
        # hull (give or take enclosed_tolerance_m) ...
        enclosed_fraction: 0.5
        # ... (m) ...
        enclosed_tolerance_m: 0.015
        # ... and seen in at most this share of the other's frames is a fragment of it (solid
        # objects do not overlap): a piece of a face that only showed beside an occluder, or a
        # side only seen from a few places.
        enclosed_max_seen: 0.5
        # A final candidate lying on a larger one's surface that was seen as an instance of its
        # own beside it in at least this share of its frames ...
        beside_together: 0.5
        # ... and in at least this share as many frames as the larger one is another object, not a
        # fragment: a neighbour that the larger one took in where the two were segmented as one;
        # neither is merged or dropped. 0 turns this off.
        beside_seen: 0.5
        # A larger candidate with parts on its surface that were seen more often than it is
        # dropped as several objects segmented as one, unless the most seen part covers at least
        # this share of its points: then it is that object seen again after it was lost, and the
        # parts are merged into it.
        restart_share: 0.5
        # After the first matching, merge tracks whose segments meet on one smooth convex surface
        # (:mod:`rf_annotate_core.joints`) in at least ``join_min_share`` of the frames where both
        # were seen, and in at least ``join_min_together`` frames: pieces of one object that the
        # segmenter cut apart (along printed artwork) in every view; never two that both carry a
        # tag (two boxes standing flush look like one printed face), then match again
        # (:func:`join_pieces`).
        join_pieces: true
        # With ``join_pieces``: the share of the frames where two final candidates were both seen
        # in which their segments must be joined to merge them.
        join_min_share: 0.3
        # With ``join_pieces``: the frames two final candidates must have been seen together in to
        # be merged.
        join_min_together: 3
        # A candidate seen in fewer than ``min_seen_frames`` frames and missed in this many frames
        # where it should have been visible is forgotten while streaming (it could no longer reach
        # ``min_visible_fraction``); 0 keeps every candidate.
        drop_after_frames: 30
        # A candidate takes into its cloud only the points of a matched instance that lie on no
        # other established candidate, or on it as well: where the segmenter joined two objects in
        # a frame (a box and the box on it), the part of the other object does not become this
        # candidate's surface, which would pull its profile towards the other's and let more of
        # the other's segments match it later. Checked only where the instance's sample had points
        # on another established candidate (its conflict, below ``max_conflict_fraction``, was not
        # 0).
        exclusive_clouds: false
        # A candidate seen in fewer than ``min_seen_frames`` frames takes at most one instance a
        # frame: another that lies on it (a part match) starts a candidate of its own. A candidate
        # started from a segment that joined two touching objects would otherwise take both
        # objects' segments as its parts once they are parted, and the second object would never
        # get a track.
        one_instance_while_young: true
        # A matched instance's points join its candidate's cloud only when at least this share of
        # them already lies on it; else the frame counts for the candidate and its cloud stays as
        # it was. A full match may have as few as ``min_inlier_fraction`` of its points on the
        # candidate: the rest is newly revealed surface, which the camera's motion shows a few per
        # cent a frame, or a neighbour that the segmenter joined to the object in this frame,
        # which would become this candidate's surface and draw the neighbour's segments to it in
        # later frames. 0 takes every match in.
        absorb_min_inlier: 0.75
        # A frame in which a candidate was visible but not matched, while half or more of its
        # visible points lie on one instance that another candidate took, does not count against
        # it (``min_visible_fraction``): the segmenter joined it to a neighbour there. Without, an
        # object that is one segment with its neighbour in most views (seen from afar) loses its
        # candidate to pruning.
        excuse_merged_views: true
        # A final candidate on whose surface lie two others that were seen as instances of their
        # own in the same frames (``min_seen_frames`` of them or more), and that together hold
        # ``restart_share`` of its points, is those two objects segmented as one where they
        # touched: it is dropped, and the two stay.
        drop_joined_pairs: true
        # With ``join_pieces``: two final candidates also count as joined in every frame where
        # both were seen when this share of one's points lies over the other's footprint on the
        # ground (x-y of the world, up being +z) ...
        nested_share: 0.8
        # ... and their lowest and highest points are within this of each other's (m): the inside
        # and the outside of one bowl or mug, which registration kept apart where the inside's
        # floor is not labelled (:func:`nested_pieces`); 0 share turns this off.
        nested_height_m: 0.015
        # With ``join_pieces``: two final candidates also count as joined in every frame where
        # both were seen when each lies this much over the other's footprint ...
        shared_footprint: 0.75
        # ... and nine tenths of the smaller one's points lie within this of the larger one's (m):
        # two pieces of one surface (a can's label cut along a seam in the frames where both
        # pieces were segments of their own), not a neighbour whose surface a larger track took
        # in, which reaches past it; 0 share turns this off.
        shared_surface_m: 0.005
        # With ``join_pieces``: two final candidates also count as joined in every frame where
        # both were seen when their lowest and highest points are within ``nested_height_m`` of
        # each other's, they come within ``wall_gap_m`` of each other, and together they lie on
        # one circle on the ground: nine tenths of their points within this share of its radius of
        # it (arcs of one bowl's wall around what stands in it); 0 turns this off.
        wall_fit: 0.25
        # See ``wall_fit`` (m).
        wall_gap_m: 0.03
        # Seed of the point sub-sampling.
        seed: 0
        # Nearest neighbours by exhaustive search instead of KD-trees (the reference path of the
        # speed benchmark; same answers, much slower).
        brute_force: false
      # Spatial profiles and w(t) (paper III-B).
      profiles:
        # The paper's threshold sigma on the normalised variance in w(t) (eq. w).
        sigma: 0.1
        # Largest gap (s) between consecutive same-channel reads of a tag that the phase may be
        # unwrapped across; a longer gap starts a new run. Unwrapping is only right while the
        # distance changes by less than lambda * phase_period / (8 pi) (about 4 cm for a pi
        # period) between two reads.
        max_gap_s: 0.25
        # Runs with fewer reads are dropped (a run needs 2 reads to give a difference).
        min_reads_per_run: 2
        # Share of a frame interval that phase runs must cover for the interval to get a tag
        # value; covered changes are scaled up to the whole interval (see
        # :func:`tag_differential_profiles`). 1.0 keeps only intervals covered end to end.
        min_coverage: 0.5
        # Width (s) of the window of a run's reads around each query time that a local straight
        # line is fitted to (it averages phase noise down while leaving linear motion exact); 0
        # interpolates linearly between neighbouring reads.
        smoothing_s: 0.1
        # A read whose unwrapped distance is further than this (m) from the median of its 3
        # neighbours on either side in its run is dropped (corrupted replies); 0 keeps every read.
        outlier_m: 0.015
      # Similarity matching (paper III-C).
      match:
        # Normalised reward (reward / weight of the instants with data, in [0, 1]) below which an
        # assigned pair is dropped and both stay unmatched. The paper thresholds nothing; 0
        # reproduces that.
        min_reward: 0.5
        # Use the paper's w(t); False sets w(t) = 1 (the paper's ablation).
        weighted: true
        # Least weighted number of instants where both profiles have data for a pair to be
        # eligible at all.
        min_overlap: 5.0
        # Quantile of |Delta s_x - Delta s_y| taken as F by the ``robust`` matcher (the paper's F
        # is the maximum, quantile 1).
        robust_quantile: 0.95
        # Assignments whose confidence is below this are dropped after the assignment, and their
        # tag and track stay unmatched: fewer labelled objects, fewer wrong labels. 0 keeps every
        # assignment. The confidence of ``coherent`` follows the observed correctness
        # (docs/matching.md), so 0.6 drops most coin flips.
        min_confidence: 0.0
        # Least extent of the antenna's path over a tag's reads (the diagonal of its bounding box,
        # m): below it the reads tell no track from another, and the tag is left unmatched
        # (:data:`REASON_STILL`) instead of taking a track by chance.
        min_antenna_travel_m: 0.01
      # Largest Chamfer distance from a frame instance to the track it is labelled with (paper
      # III-D) (m).
      reproject_max_distance_m: 0.03
      # A frame instance that the registration matched to a final track, alone in its frame, keeps
      # that track where it lies within ``reproject_max_distance_m`` of it, though another lies
      # nearer (a track that took a segment of two touching objects in some frames explains either
      # object as well as the object's own track); False gives each instance the nearest track
      # (:class:`~rf_annotate_core.reprojection.Reprojector`).
      reproject_follow_registration: true
      # Points of each frame instance kept for the reprojection (a seeded sample; 0 keeps all), so
      # memory grows by a few kB per frame, not by the clouds.
      reproject_samples: 256
      # A frame instance whose points lie partly off its track (at least ``split_off_own_m`` from
      # it) and within this of another track (m) is split between them
      # (:func:`~rf_annotate_core.reprojection.split_mixed`): one segment over two touching
      # objects in a frame where the tracks keep them apart; 0 turns it off.
      split_within_m: 0.01
      # See ``split_within_m`` (m).
      split_off_own_m: 0.02
      # Least share of an instance's points for another track to take a part of it.
      split_min_share: 0.15
      # Least number of its points for the same.
      split_min_points: 12
      # Unlabelled pixels that the frame's segments together enclose (no path to the image's edge
      # but through a segment: a bowl's floor, too low over the table to be segmented, whose
      # outline is its inside, its rim and a neighbour in front; a seam between two objects) take
      # the nearest segment's track in the labelled masks
      # (:func:`~rf_annotate_core.reprojection.fill_enclosed`); the instances' clouds, and so
      # registration and matching, stay as segmented.
      fill_enclosed: true
      # The antenna's boresight in its own frame (the tag reads' ``header.frame_id``): +x by REP
      # 103. The matcher's RSSI beam model turns it with each frame's antenna pose. (0, 0, 0) says
      # it is unknown: the beam is then taken to aim at the middle of the tracks.
      antenna_boresight: [1.0, 0.0, 0.0]
