"""Media at the edges: video files, frame sources, the publishing and recording loops.

- :mod:`~service.media.video`: read, probe and write video files;
- :mod:`~service.media.sources`: frame sources (file, URL, camera, synthetic clip);
- :mod:`~service.media.publish`: a source to a zenoh key at its frame rate;
- :mod:`~service.media.record`: a stabilized feed to a video file plus a meta CSV;
- :mod:`~service.media.tables`: per-frame report tables (CSV / JSON);
- :mod:`~service.media.shared`: where the shared real clips and orthophotos are.

The clients (``clients/``) are thin command lines over these.
"""
