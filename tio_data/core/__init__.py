"""The domain model: records and samples, boxes, text, image ids, images, token lengths,
the paper's table."""
