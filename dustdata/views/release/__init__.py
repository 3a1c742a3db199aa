"""Dataset releases: a self-contained, versioned folder that anyone can verify, cite and diff.

:func:`~dustdata.views.release.assemble.make_release` writes one from a build;
:func:`~dustdata.views.release.verify.verify_release` checks one, wherever it was downloaded.
See ``docs/release.md`` for what a release holds and the versioning rules.
"""
