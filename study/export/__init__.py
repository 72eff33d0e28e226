"""Exports of a study's data root into the field's own formats and viewers.

* :mod:`study.export.bids` -- Motion-BIDS (BIDS 1.9+, the ``motion`` datatype), checked by the
  official validator;
* :mod:`study.export.foxglove` -- MCAP files with Foxglove schemas (3D panels without configuration);
* :mod:`study.export.viewer` -- a Rerun recording (``.rrd``) of a study's recordings.

Each reads the data root only through the typed readers of :mod:`study.data` (and the analysis
package's checks), exports only enrolled participants who consented, and never writes into the
data root.
"""
