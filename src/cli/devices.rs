//! `contactgen devices`: every adapter wgpu sees, with the limits and features contactgen uses,
//! and which one `CONTACTGEN_ADAPTER` / the default preference would pick.

use super::args::Args;
use crate::gpu::{list_adapters, NO_ADAPTER};
use crate::{Error, Result};

pub fn run(rest: &[String]) -> Result<i32> {
    let a = Args::parse(rest, &["json"])?;
    let json = a.flag("json");
    a.finish()?;
    if !a.positional.is_empty() {
        return Err(Error::usage(format!(
            "devices takes no positional arguments, got {:?}",
            a.positional
        )));
    }
    let list = list_adapters();
    if list.is_empty() {
        return Err(Error::gpu(NO_ADAPTER));
    }
    if json {
        let v: Vec<serde_json::Value> = list
            .iter()
            .map(|s| {
                serde_json::json!({
                    "name": s.name, "backend": s.backend, "device_type": s.device_type,
                    "driver": s.driver, "driver_info": s.driver_info,
                    "subgroup": s.subgroup, "subgroup_min_size": s.subgroup_min_size,
                    "subgroup_max_size": s.subgroup_max_size, "shader_f16": s.shader_f16,
                    "timestamp_query": s.timestamp_query,
                    "max_storage_buffer_binding_size": s.max_storage_buffer_binding_size,
                    "max_buffer_size": s.max_buffer_size,
                    "max_compute_workgroup_storage_size": s.max_compute_workgroup_storage_size,
                    "max_compute_invocations_per_workgroup": s.max_compute_invocations_per_workgroup,
                    "max_compute_workgroups_per_dimension": s.max_compute_workgroups_per_dimension,
                    "min_storage_buffer_offset_alignment": s.min_storage_buffer_offset_alignment,
                })
            })
            .collect();
        println!("{}", serde_json::Value::Array(v));
        return Ok(0);
    }
    for (i, s) in list.iter().enumerate() {
        println!("[{i}] {}", s.name);
        println!(
            "    backend {}, type {}, driver {} {}",
            s.backend, s.device_type, s.driver, s.driver_info
        );
        println!(
            "    features: subgroup {} (size {}..{}), shader-f16 {}, timestamp-query {}",
            s.subgroup, s.subgroup_min_size, s.subgroup_max_size, s.shader_f16, s.timestamp_query
        );
        println!(
            "    limits: max_storage_buffer_binding_size {} MiB, max_buffer_size {} MiB, \
             workgroup storage {} KiB, {} invocations/workgroup, {} workgroups/dim, \
             storage offset alignment {}",
            s.max_storage_buffer_binding_size >> 20,
            s.max_buffer_size >> 20,
            s.max_compute_workgroup_storage_size >> 10,
            s.max_compute_invocations_per_workgroup,
            s.max_compute_workgroups_per_dimension,
            s.min_storage_buffer_offset_alignment
        );
    }
    match std::env::var("CONTACTGEN_ADAPTER") {
        Ok(f) if !f.is_empty() => println!("CONTACTGEN_ADAPTER={f:?} selects by name substring"),
        _ => println!("default choice: discrete > integrated > virtual > cpu (set CONTACTGEN_ADAPTER to override)"),
    }
    Ok(0)
}
