"""The defaults of the reconstruction pipeline (:mod:`cvmrdesc.sfm`): a leaf module, so that the command
line can show them without pycolmap installed. Each step's keys are its option names."""

DEFAULT_CONF = {
    # chosen on training-side sets (docs/RESULTS.md): COLMAP's own keypoints gave more 3D points than
    # OpenCV's SIFT (sceaux-castle 11,807 against 9,664; temple-ring 8,003 against 7,395), and half
    # COLMAP's contrast threshold (0.01 in OpenCV's convention, COLMAP's peak threshold 0.02 / 3 = 0.0067
    # becomes 0.0033) more again (14,015; 10,122), as MRDesc still matches the fainter blobs. 16,384 rather
    # than COLMAP's 8,192 blobs, as that cap dropped whole fine octaves of sceaux-castle's at this threshold:
    # 15,437 3D points instead of 14,491 with 0.5.0, and as many with 32,768; kermit, et and temple-ring,
    # whose images hold fewer blobs, unchanged (2026-12-17)
    "extract": {
        "num_keypoints": 16384,
        "detector": "colmap-sift",
        "contrast_threshold": 0.01,
        "precision": "auto",
        "variant": "standard",
        "batch_size": None,  # the extractor's: 8 on the CPU (MRDescExtractor's batch_size)
        # opt-in: the refiner's second network costs time per keypoint (docs/MODEL.md, "Geometry refiner")
        "refine_geometry": False,
        # opt-in, with refine_geometry: each keypoint described at SIFT's and at the refined geometry, pairs
        # matched by the nearer (docs/MODEL.md, "0.5.1": the most inlier matches on the Strecha scenes; on
        # sceaux-castle 1.8x the extraction's time and 3.5x the matching's, docs/RESULTS.md)
        "hypotheses": False,
        # opt-in: each keypoint's affine and square regions side by side, 256-D (MRDescExtractor's two_regions;
        # docs/MODEL.md, "Two regions a keypoint": FPR95 2.92% against 3.24%, about twice the description's time)
        "two_regions": False,
    },
    "match": {"pairs": "exhaustive", "ratio": None},
    "reconstruct": {
        "camera_model": "SIMPLE_RADIAL",
        "camera_mode": "per_image",
        # COLMAP's ImageReader.camera_params: the model's parameters, comma-separated in COLMAP's order and pixel
        # convention, for every camera instead of the focal length from EXIF or COLMAP's guess from the image size
        "camera_params": None,
        # a known calibration: bundle adjustment keeps camera_params' focal lengths and distortion; with the
        # Strecha scenes' true K it took this pipeline's aligned rotation errors from 0.28-0.56 to 0.05-0.13
        # degrees (docs/RESULTS.md, "Known intrinsics in `cvmrdesc reconstruct`")
        "fixed_intrinsics": False,
        "mapper": "incremental",
        "seed": 0,
    },
}
