//! Arrow schema of the decision-step table and conversion between rows and record batches.
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, UInt32Type, UInt64Type};
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array,
    RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};

use crate::dataset::Dims;
use crate::record::{ChunkStates, DecisionStep};

fn fsl(item: DataType, size: usize) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", item, false)), size as i32)
}

/// The table's schema for the given dimensions.
pub(crate) fn schema(dims: &Dims) -> SchemaRef {
    let n = dims.chunk_len + 1;
    let f = |name: &str, dt: DataType| Field::new(name, dt, false);
    Arc::new(Schema::new(vec![
        f("episode_id", DataType::UInt64),
        f("decision_index", DataType::UInt32),
        f("env_step", DataType::UInt32),
        f("task", DataType::Utf8),
        f("variant_index", DataType::UInt32),
        f("variant_seed", DataType::UInt32),
        f("policy_id", DataType::Utf8),
        f("obs_noise", DataType::Float32),
        f("latent", fsl(DataType::Float32, dims.latent)),
        f(
            "chunk",
            fsl(DataType::Float32, dims.chunk_len * dims.action_dim),
        ),
        f("obs_t", fsl(DataType::Float64, dims.obs)),
        f("obs_tk", fsl(DataType::Float64, dims.obs)),
        f("goal", fsl(DataType::Float64, 3)),
        f("state_hand", fsl(DataType::Float64, 3 * n)),
        f("state_tcp", fsl(DataType::Float64, 3 * n)),
        f("state_gripper", fsl(DataType::Float64, n)),
        f("state_object_pos", fsl(DataType::Float64, 3 * n)),
        f("state_object_quat", fsl(DataType::Float64, 4 * n)),
        f("state_touching", fsl(DataType::Boolean, n)),
        f("state_obj_to_target", fsl(DataType::Float64, n)),
        f("steps_executed", DataType::UInt32),
        f("chunk_reward", DataType::Float32),
        f("chunk_success", DataType::Boolean),
        f("episode_success", DataType::Boolean),
        f("episode_success_step", DataType::Int32),
        f("episode_length", DataType::UInt32),
    ]))
}

fn list(values: ArrayRef, item: DataType, size: usize) -> ArrayRef {
    let field = Arc::new(Field::new("item", item, false));
    Arc::new(FixedSizeListArray::new(field, size as i32, values, None))
}

fn f32_list(rows: &[DecisionStep], size: usize, get: impl Fn(&DecisionStep) -> &[f32]) -> ArrayRef {
    let flat: Vec<f32> = rows.iter().flat_map(|r| get(r).iter().copied()).collect();
    list(Arc::new(Float32Array::from(flat)), DataType::Float32, size)
}

fn f64_list(rows: &[DecisionStep], size: usize, get: impl Fn(&DecisionStep) -> &[f64]) -> ArrayRef {
    let flat: Vec<f64> = rows.iter().flat_map(|r| get(r).iter().copied()).collect();
    list(Arc::new(Float64Array::from(flat)), DataType::Float64, size)
}

/// Rows to one record batch. Rows must have been validated against `dims`.
pub(crate) fn to_batch(rows: &[DecisionStep], dims: &Dims) -> Result<RecordBatch, String> {
    let n = dims.chunk_len + 1;
    let u32s = |get: fn(&DecisionStep) -> u32| -> ArrayRef {
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(get)))
    };
    let bools = |get: fn(&DecisionStep) -> bool| -> ArrayRef {
        Arc::new(BooleanArray::from(rows.iter().map(get).collect::<Vec<_>>()))
    };
    let touching: Vec<bool> = rows
        .iter()
        .flat_map(|r| r.states.touching.iter().copied())
        .collect();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(
            rows.iter().map(|r| r.episode_id),
        )),
        u32s(|r| r.decision_index),
        u32s(|r| r.env_step),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.task.as_str()),
        )),
        u32s(|r| r.variant_index),
        u32s(|r| r.variant_seed),
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.policy_id.as_str()),
        )),
        Arc::new(Float32Array::from_iter_values(
            rows.iter().map(|r| r.obs_noise),
        )),
        f32_list(rows, dims.latent, |r| &r.latent),
        f32_list(rows, dims.chunk_len * dims.action_dim, |r| &r.chunk),
        f64_list(rows, dims.obs, |r| &r.obs_t),
        f64_list(rows, dims.obs, |r| &r.obs_tk),
        f64_list(rows, 3, |r| &r.goal),
        f64_list(rows, 3 * n, |r| &r.states.hand),
        f64_list(rows, 3 * n, |r| &r.states.tcp),
        f64_list(rows, n, |r| &r.states.gripper),
        f64_list(rows, 3 * n, |r| &r.states.object_pos),
        f64_list(rows, 4 * n, |r| &r.states.object_quat),
        list(Arc::new(BooleanArray::from(touching)), DataType::Boolean, n),
        f64_list(rows, n, |r| &r.states.obj_to_target),
        u32s(|r| r.steps_executed),
        Arc::new(Float32Array::from_iter_values(
            rows.iter().map(|r| r.chunk_reward),
        )),
        bools(|r| r.chunk_success),
        bools(|r| r.episode_success),
        Arc::new(Int32Array::from_iter_values(
            rows.iter().map(|r| r.episode_success_step),
        )),
        u32s(|r| r.episode_length),
    ];
    RecordBatch::try_new(schema(dims), columns).map_err(|e| e.to_string())
}

/// Column accessors that turn a missing or mistyped column into a message naming it.
struct Columns<'a> {
    batch: &'a RecordBatch,
}

impl<'a> Columns<'a> {
    fn col(&self, name: &str) -> Result<&'a ArrayRef, String> {
        self.batch
            .column_by_name(name)
            .ok_or_else(|| format!("missing column '{name}'"))
    }
    fn typed<T>(&self, name: &str, f: impl Fn(&'a ArrayRef) -> Option<T>) -> Result<T, String> {
        let c = self.col(name)?;
        if c.null_count() > 0 {
            return Err(format!("column '{name}' has nulls"));
        }
        f(c).ok_or_else(|| format!("column '{name}' has type {}", c.data_type()))
    }
    fn u64(&self, name: &str) -> Result<&'a [u64], String> {
        self.typed(name, |c| {
            c.as_primitive_opt::<UInt64Type>().map(|a| &a.values()[..])
        })
    }
    fn u32(&self, name: &str) -> Result<&'a [u32], String> {
        self.typed(name, |c| {
            c.as_primitive_opt::<UInt32Type>().map(|a| &a.values()[..])
        })
    }
    fn i32(&self, name: &str) -> Result<&'a [i32], String> {
        self.typed(name, |c| {
            c.as_primitive_opt::<Int32Type>().map(|a| &a.values()[..])
        })
    }
    fn f32(&self, name: &str) -> Result<&'a [f32], String> {
        self.typed(name, |c| {
            c.as_primitive_opt::<Float32Type>().map(|a| &a.values()[..])
        })
    }
    fn str(&self, name: &str) -> Result<&'a StringArray, String> {
        self.typed(name, |c| c.as_string_opt::<i32>())
    }
    fn bool(&self, name: &str) -> Result<&'a BooleanArray, String> {
        self.typed(name, |c| c.as_boolean_opt())
    }
    fn list(&self, name: &str, size: usize) -> Result<&'a FixedSizeListArray, String> {
        let l = self.typed(name, |c| c.as_fixed_size_list_opt())?;
        if l.value_length() as usize != size {
            return Err(format!(
                "column '{name}' holds {} values a row, the dataset's dimensions need {size}",
                l.value_length()
            ));
        }
        Ok(l)
    }
    fn f32_list(&self, name: &str, size: usize) -> Result<&'a [f32], String> {
        let l = self.list(name, size)?;
        let (start, len) = (l.offset() * size, l.len() * size);
        l.values()
            .as_primitive_opt::<Float32Type>()
            .map(|a| &a.values()[start..start + len])
            .ok_or_else(|| format!("column '{name}' does not hold float32"))
    }
    fn f64_list(&self, name: &str, size: usize) -> Result<&'a [f64], String> {
        let l = self.list(name, size)?;
        let (start, len) = (l.offset() * size, l.len() * size);
        l.values()
            .as_primitive_opt::<Float64Type>()
            .map(|a| &a.values()[start..start + len])
            .ok_or_else(|| format!("column '{name}' does not hold float64"))
    }
    fn bool_list(&self, name: &str, size: usize) -> Result<Vec<bool>, String> {
        let l = self.list(name, size)?;
        let b = l
            .values()
            .as_boolean_opt()
            .ok_or_else(|| format!("column '{name}' does not hold booleans"))?;
        let start = l.offset() * size;
        Ok((start..start + l.len() * size)
            .map(|i| b.value(i))
            .collect())
    }
}

/// A record batch back to rows, checking column names, types and list sizes.
pub(crate) fn from_batch(batch: &RecordBatch, dims: &Dims) -> Result<Vec<DecisionStep>, String> {
    let c = Columns { batch };
    let n = dims.chunk_len + 1;
    let rows = batch.num_rows();
    let chunk_size = dims.chunk_len * dims.action_dim;
    let episode_id = c.u64("episode_id")?;
    let decision_index = c.u32("decision_index")?;
    let env_step = c.u32("env_step")?;
    let task = c.str("task")?;
    let variant_index = c.u32("variant_index")?;
    let variant_seed = c.u32("variant_seed")?;
    let policy_id = c.str("policy_id")?;
    let obs_noise = c.f32("obs_noise")?;
    let latent = c.f32_list("latent", dims.latent)?;
    let chunk = c.f32_list("chunk", chunk_size)?;
    let obs_t = c.f64_list("obs_t", dims.obs)?;
    let obs_tk = c.f64_list("obs_tk", dims.obs)?;
    let goal = c.f64_list("goal", 3)?;
    let hand = c.f64_list("state_hand", 3 * n)?;
    let tcp = c.f64_list("state_tcp", 3 * n)?;
    let gripper = c.f64_list("state_gripper", n)?;
    let object_pos = c.f64_list("state_object_pos", 3 * n)?;
    let object_quat = c.f64_list("state_object_quat", 4 * n)?;
    let touching = c.bool_list("state_touching", n)?;
    let obj_to_target = c.f64_list("state_obj_to_target", n)?;
    let steps_executed = c.u32("steps_executed")?;
    let chunk_reward = c.f32("chunk_reward")?;
    let chunk_success = c.bool("chunk_success")?;
    let episode_success = c.bool("episode_success")?;
    let episode_success_step = c.i32("episode_success_step")?;
    let episode_length = c.u32("episode_length")?;
    let slice = |v: &[f64], size: usize, i: usize| v[i * size..(i + 1) * size].to_vec();
    Ok((0..rows)
        .map(|i| DecisionStep {
            episode_id: episode_id[i],
            decision_index: decision_index[i],
            env_step: env_step[i],
            task: task.value(i).to_string(),
            variant_index: variant_index[i],
            variant_seed: variant_seed[i],
            policy_id: policy_id.value(i).to_string(),
            obs_noise: obs_noise[i],
            latent: latent[i * dims.latent..(i + 1) * dims.latent].to_vec(),
            chunk: chunk[i * chunk_size..(i + 1) * chunk_size].to_vec(),
            obs_t: slice(obs_t, dims.obs, i),
            obs_tk: slice(obs_tk, dims.obs, i),
            goal: [goal[3 * i], goal[3 * i + 1], goal[3 * i + 2]],
            states: ChunkStates {
                hand: slice(hand, 3 * n, i),
                tcp: slice(tcp, 3 * n, i),
                gripper: slice(gripper, n, i),
                object_pos: slice(object_pos, 3 * n, i),
                object_quat: slice(object_quat, 4 * n, i),
                touching: touching[i * n..(i + 1) * n].to_vec(),
                obj_to_target: slice(obj_to_target, n, i),
            },
            steps_executed: steps_executed[i],
            chunk_reward: chunk_reward[i],
            chunk_success: chunk_success.value(i),
            episode_success: episode_success.value(i),
            episode_success_step: episode_success_step[i],
            episode_length: episode_length[i],
        })
        .collect())
}
