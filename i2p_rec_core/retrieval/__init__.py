"""Retrieval: the map rows nearest a query descriptor, and what re-ranks and qualifies them.

* :mod:`.search` - top-K by exact numpy search or a FAISS index, and PCA-whitening of descriptors;
* :mod:`.check` - the BEV check: the retrieved scans near the top-1 re-ranked by full-resolution BEV similarity;
* :mod:`.confidence` - the answer's confidence, a ratio test against the best other place;
* :mod:`.sequence` - optional sequence matching over the last N frames of a stream.

Pure numpy (FAISS imported on first use); the Localizer calls these stages in this order.
"""

from __future__ import annotations

from .check import VerifyConfig, bev_features, verify_ranking
from .confidence import CONFIDENCE_RADIUS_M, CONFIDENCE_ROWS, confident_enough, place_confidence
from .search import PcaWhitening, SearchIndex, build_index, fit_pca, search, squared_distances, squared_norms
from .sequence import SequenceConfig, SequenceMatcher, sequence_distances

__all__ = [
    'CONFIDENCE_RADIUS_M',
    'CONFIDENCE_ROWS',
    'PcaWhitening',
    'SearchIndex',
    'SequenceConfig',
    'SequenceMatcher',
    'VerifyConfig',
    'bev_features',
    'build_index',
    'confident_enough',
    'fit_pca',
    'place_confidence',
    'search',
    'sequence_distances',
    'squared_distances',
    'squared_norms',
    'verify_ranking',
]
