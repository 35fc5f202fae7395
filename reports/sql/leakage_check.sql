-- Leakage check: groups of audited images that share a source video, file bytes, duplicate group or file name across splits (all 0 = no leak).
WITH s AS (
    SELECT split, file_name, CAST(source_video_id AS VARCHAR) AS source_video_id,
           CAST(sha256 AS VARCHAR) AS sha256, CAST(dup_group AS VARCHAR) AS dup_group
    FROM splits
), keys AS (
    SELECT 'source_video_id' AS shared, source_video_id AS value, split FROM s
    UNION ALL SELECT 'sha256', sha256, split FROM s
    UNION ALL SELECT 'dup_group', dup_group, split FROM s
    UNION ALL SELECT 'file_name', file_name, split FROM s
), groups AS (
    SELECT shared, value, count(DISTINCT split) AS n_splits, count(*) AS n_images
    FROM keys
    WHERE value IS NOT NULL
    GROUP BY shared, value
)
SELECT shared,
       count(*) FILTER (WHERE n_splits > 1) AS groups_across_splits,
       CAST(coalesce(sum(n_images) FILTER (WHERE n_splits > 1), 0) AS BIGINT) AS images_involved,
       CASE WHEN count(*) FILTER (WHERE n_splits > 1) = 0 THEN 'ok' ELSE 'LEAK' END AS status
FROM (SELECT * FROM groups UNION ALL
      SELECT shared, NULL, 0, 0 FROM (VALUES ('source_video_id'), ('sha256'), ('dup_group'),
                                             ('file_name')) t(shared))
GROUP BY shared
ORDER BY shared;
