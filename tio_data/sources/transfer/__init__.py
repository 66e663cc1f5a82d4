"""The transfer layer of ``tio-data sources fetch``: HTTP files (resumable, mirrors,
checksums), safe archive extraction, hub files, OpenImages images from the public bucket,
and the plan that ties them together. Independent of the catalog: every function takes
typed items, so each can be tested alone against a local server."""
