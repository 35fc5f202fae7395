-- The 50 annotations most worth a look, ranked, with the clean manifest's issues for each image.
SELECT rank, kind, round(score, 4) AS score, split, file_name, labels, issues, dup_group, detail
FROM ambiguity_manifest
ORDER BY rank
LIMIT 50;
