-- Most ambiguous images per label: the 5 highest-scoring ambiguity rows that name each label.
WITH per_label AS (
    SELECT unnest(labels) AS label, rank, split, file_name, kind, score
    FROM ambiguity
), ranked AS (
    SELECT *, row_number() OVER (PARTITION BY label ORDER BY score DESC, rank) AS k
    FROM per_label
)
SELECT l.label_index, r.label, l.name, r.k, r.split, r.file_name, r.kind,
       round(r.score, 4) AS score, r.rank AS overall_rank
FROM ranked r
JOIN labels l USING (label)
WHERE r.k <= 5
ORDER BY l.label_index, r.k;
